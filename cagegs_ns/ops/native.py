"""The fused MVC + exact-Jacobian kernel (``csrc/mvc_jacobian.cu``), built on first use.

The PyTorch path (:mod:`cagegs_ns.ops.jacobian`) differentiates the MVC formula by reverse-mode
AD over [points × faces] tensors, so every intermediate goes through memory three times. The
kernel computes the same formula per point in registers, carrying the gradient forward (dual
numbers with three tangents): on CUDA it is built with ``nvcc`` for the GPU's own architecture, on
the CPU with the system C++ compiler (threads over points). Both are plain C libraries loaded with
``ctypes``: no PyTorch headers, so a build takes seconds, not the minutes of a torch extension.
A second entry point (:func:`basis`) gives the MVC weights and their gradients themselves, which
:class:`~cagegs_ns.cage.edit.CageField` stores for live editing. A third pair (:func:`phi` and
:func:`phi_vjp`) serves cage learning, where the cage vertices are the variables: the normalised
coordinates with the PyTorch path's surface snapping, and their vector-Jacobian product with
respect to the vertices, in a handful of launches instead of the hundreds of small kernels that
PyTorch's autograd runs for the same formula.

Builds are cached under ``$CAGEGS_CACHE`` (default ``~/.cache/cagegs_ns``), keyed by the source,
the compiler and its flags. ``CAGEGS_NATIVE=0`` turns the kernel off; a missing compiler or a
failed build falls back to PyTorch with one warning that says why.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Iterator
from contextvars import ContextVar
from pathlib import Path

import torch
from torch import Tensor

SOURCE = Path(__file__).with_name("csrc") / "mvc_jacobian.cu"

_LOCK = threading.Lock()
_LIBS: dict[str, ctypes.CDLL | None] = {}
_ERRORS: dict[str, str] = {}
_WARNED: set[str] = set()

_ARGTYPES = [
    ctypes.c_void_p,  # points
    ctypes.c_int64,  # num_p
    ctypes.c_void_p,  # verts
    ctypes.c_void_p,  # disp
    ctypes.c_int64,  # num_v
    ctypes.c_void_p,  # faces
    ctypes.c_int64,  # num_f
    ctypes.c_double,  # scale
    ctypes.c_void_p,  # mapped
    ctypes.c_void_p,  # jac
    ctypes.c_void_p,  # wsum
    ctypes.c_void_p,  # flag
]

_CAGE_ARGTYPES = [
    ctypes.c_void_p,  # points
    ctypes.c_int64,  # num_p
    ctypes.c_void_p,  # verts
    ctypes.c_int64,  # num_v
    ctypes.c_void_p,  # faces
    ctypes.c_int64,  # num_f
]
"""The leading arguments of the entry points that take points and a cage (all but the Jacobian's,
which has the displacement between the vertices and their count)."""

_BASIS_ARGTYPES = _CAGE_ARGTYPES + [
    ctypes.c_double,  # scale
    ctypes.c_void_p,  # basis
    ctypes.c_void_p,  # wsum
    ctypes.c_void_p,  # flag
]

_PHI_ARGTYPES = _CAGE_ARGTYPES + [
    ctypes.c_void_p,  # wf (scratch [P, F, 3])
    ctypes.c_void_p,  # status (scratch [P, F])
    ctypes.c_void_p,  # phi
    ctypes.c_void_p,  # wsum
    ctypes.c_void_p,  # wraw
    ctypes.c_void_p,  # mode
]

_PHI_VJP_ARGTYPES = _CAGE_ARGTYPES + [
    ctypes.c_void_p,  # phi
    ctypes.c_void_p,  # wraw
    ctypes.c_void_p,  # mode
    ctypes.c_void_p,  # grad_phi
    ctypes.c_void_p,  # gpair (out [P, F, 9])
]


_PATCH_ARGTYPES = [
    ctypes.c_void_p,  # deformed
    ctypes.c_int64,  # num_p
    ctypes.c_void_p,  # idx
    ctypes.c_int64,  # k
    ctypes.c_void_p,  # normals
    ctypes.c_void_p,  # offsets
    ctypes.c_double,  # bend
    ctypes.c_void_p,  # normal_out
    ctypes.c_void_p,  # p2f_out
    ctypes.c_void_p,  # tangents
]


_FUSED: ContextVar[bool] = ContextVar("cagegs_fused_kernels", default=False)


@contextlib.contextmanager
def fused_kernels(enabled: bool = True) -> Iterator[None]:
    """Within the block, cage learning's hot spots run this library's fused kernels instead of
    PyTorch's autograd, which launches hundreds of small kernels for each (kernel launches bound
    a CUDA-graphed learning step): :func:`cagegs_ns.ops.mvc.mean_value_coordinates` of float64
    points without gradient (:func:`phi`, :func:`phi_vjp`) and the patch terms of cage learning's
    normal and point-to-surface losses (:func:`patch_terms`). The caller checks :func:`available`
    before entering."""
    token = _FUSED.set(enabled)
    try:
        yield
    finally:
        _FUSED.reset(token)


def fused_kernels_on() -> bool:
    """Whether :func:`fused_kernels` is on here."""
    return _FUSED.get()


class NativeBuildError(RuntimeError):
    """The kernel could not be built or loaded (the message says why)."""


def enabled() -> bool:
    """False when ``CAGEGS_NATIVE`` is set to 0/false/no/off."""
    return os.environ.get("CAGEGS_NATIVE", "1").strip().lower() not in {"0", "false", "no", "off"}


def cache_dir() -> Path:
    return Path(os.environ.get("CAGEGS_CACHE") or Path.home() / ".cache" / "cagegs_ns") / "native"


def _cxx() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _nvcc() -> str | None:
    for root in (os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH")):
        if root and (Path(root) / "bin" / "nvcc").exists():
            return str(Path(root) / "bin" / "nvcc")
    if shutil.which("nvcc"):
        return shutil.which("nvcc")
    default = Path("/usr/local/cuda/bin/nvcc")
    return str(default) if default.exists() else None


def _version(tool: str) -> str:
    try:
        out = subprocess.run([tool, "--version"], capture_output=True, text=True, timeout=60)
        return out.stdout + out.stderr
    except (OSError, subprocess.SubprocessError) as exc:
        return repr(exc)


def _build_command(key: str, out: Path) -> list[str]:
    if key == "cpu":
        cxx = _cxx()
        if cxx is None:
            raise NativeBuildError("no C++ compiler found (set CXX, or install g++)")
        return [
            cxx,
            "-O3",
            "-pthread",
            "-shared",
            "-fPIC",
            "-std=c++14",
            "-x",
            "c++",
            str(SOURCE),
            "-o",
            str(out),
        ]
    nvcc = _nvcc()
    if nvcc is None:
        raise NativeBuildError("nvcc not found (set CUDA_HOME, or put nvcc on PATH)")
    arch = key.split("_", 1)[1]  # e.g. "90"
    return [
        nvcc, "-O3", "-shared", "-Xcompiler", "-fPIC", "-std=c++14",
        f"-gencode=arch=compute_{arch},code=[sm_{arch},compute_{arch}]",
        str(SOURCE), "-o", str(out),
    ]  # fmt: skip


def _device_key(device: torch.device) -> str:
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        return f"cuda_{major}{minor}"
    raise NativeBuildError(f"no native kernel for device type {device.type!r}")


def _build(key: str) -> ctypes.CDLL:
    if not SOURCE.exists():
        raise NativeBuildError(f"kernel source missing: {SOURCE}")
    probe = _build_command(key, Path("OUT"))
    digest = hashlib.sha256(SOURCE.read_bytes())
    digest.update(" ".join(probe).encode())
    digest.update(_version(probe[0]).encode())
    lib_path = cache_dir() / f"mvc_jacobian_{key}_{digest.hexdigest()[:16]}.so"
    if not lib_path.exists():
        lib_path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=lib_path.parent) as tmp:
            tmp_out = Path(tmp) / lib_path.name
            cmd = _build_command(key, tmp_out)
            try:
                res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            except (OSError, subprocess.SubprocessError) as exc:
                raise NativeBuildError(f"{cmd[0]} failed to run: {exc}") from exc
            if res.returncode != 0 or not tmp_out.exists():
                tail = (res.stderr or res.stdout).strip().splitlines()[-12:]
                raise NativeBuildError(f"build failed ({' '.join(cmd)}):\n" + "\n".join(tail))
            os.replace(tmp_out, lib_path)
    try:
        lib = ctypes.CDLL(str(lib_path))
    except OSError as exc:
        raise NativeBuildError(f"could not load {lib_path}: {exc}") from exc
    tail = [ctypes.c_int] if key == "cpu" else [ctypes.c_void_p, ctypes.c_int]
    suffix = "cpu" if key == "cpu" else "cuda"
    entry_points = (
        ("mvc_jacobian", _ARGTYPES),
        ("mvc_basis", _BASIS_ARGTYPES),
        ("mvc_phi", _PHI_ARGTYPES),
        ("mvc_phi_vjp", _PHI_VJP_ARGTYPES),
        ("patch_terms", _PATCH_ARGTYPES),
    )
    for name, argtypes in entry_points:
        fn = getattr(lib, f"cagegs_{name}_{suffix}")
        fn.argtypes = argtypes + tail
        fn.restype = ctypes.c_int
    return lib


def load(device: torch.device | str) -> ctypes.CDLL:
    """The built library for ``device`` (building it once); raises :class:`NativeBuildError`."""
    key = _device_key(torch.device(device))
    with _LOCK:
        if key not in _LIBS:
            try:
                _LIBS[key] = _build(key)
            except NativeBuildError as exc:
                _LIBS[key] = None
                _ERRORS[key] = str(exc)
        lib = _LIBS[key]
    if lib is None:
        raise NativeBuildError(_ERRORS[key])
    return lib


def available(device: torch.device | str, warn: bool = True) -> bool:
    """Whether the kernel can run on ``device`` (builds it on first call; warns once if not)."""
    if not enabled():
        return False
    try:
        load(device)
        return True
    except NativeBuildError as exc:
        key = str(torch.device(device).type)
        if warn and key not in _WARNED:
            _WARNED.add(key)
            warnings.warn(
                f"fused MVC-Jacobian kernel unavailable on {key}, using the slower PyTorch path: {exc}",
                RuntimeWarning,
                stacklevel=3,
            )
        return False


BACKENDS = ("auto", "native", "torch")
"""Backends of the exact path: ``"auto"`` (the kernel when it builds, else PyTorch, with one warning),
``"native"`` (the kernel or an error) or ``"torch"``."""


def use_kernel(backend: str, device: torch.device | str) -> bool:
    """Whether the exact path runs the fused kernel for ``backend`` (one of :data:`BACKENDS`) on ``device``.

    Raises:
        ValueError: an unknown backend.
        NativeBuildError: ``"native"`` and the kernel cannot be built or loaded (the message says why).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "native":
        load(device)
        return True
    return backend == "auto" and available(device)


def _launch(lib: ctypes.CDLL, name: str, args: list, device: torch.device) -> None:
    """Calls entry point ``cagegs_<name>_<cpu|cuda>`` (on CUDA on the current stream)."""
    if device.type == "cuda":
        with torch.cuda.device(device):
            stream = torch.cuda.current_stream(device).cuda_stream
            code = getattr(lib, f"cagegs_{name}_cuda")(*args, ctypes.c_void_p(stream), device.index or 0)
        if code != 0:
            raise RuntimeError(f"fused {name} kernel launch failed (cudaError {code})")
    elif getattr(lib, f"cagegs_{name}_cpu")(*args, torch.get_num_threads()) != 0:
        raise RuntimeError(f"fused {name} kernel could not start its threads")


def _cage_inputs(points: Tensor, verts: Tensor, faces: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Points, cage vertices (float64) and faces (int64) as the kernels read them: detached,
    contiguous, on the points' device."""
    device = points.device
    pts = points.detach().to(torch.float64).contiguous()
    vs = verts.detach().to(device=device, dtype=torch.float64).contiguous()
    fc = faces.detach().to(device=device, dtype=torch.int64).contiguous()
    return pts, vs, fc


def map_and_jacobian(
    points: Tensor, verts: Tensor, disp: Tensor, faces: Tensor, scale: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Cage map, exact J and W of finite points, by the fused kernel (no surface fix-up).

    Args:
        points: [P, 3] float64 finite points.
        verts: [V, 3] float64 source cage; disp: [V, 3] float64 ``C' - C``; faces: [F, 3] int64.
        scale: the source cage's bounding-box diagonal.

    Returns:
        mapped [P, 3], jac [P, 3, 3], wsum [P] (float64) and flag [P] bool: True where the kernel
        left the point to the PyTorch path (on the cage surface, or a non-finite result); the
        other outputs are undefined there.
    """
    device = points.device
    lib = load(device)
    pts, vs, fc = _cage_inputs(points, verts, faces)
    dv = disp.detach().to(device=device, dtype=torch.float64).contiguous()
    num = pts.shape[0]
    mapped = torch.empty(num, 3, dtype=torch.float64, device=device)
    jac = torch.empty(num, 3, 3, dtype=torch.float64, device=device)
    wsum = torch.empty(num, dtype=torch.float64, device=device)
    flag = torch.empty(num, dtype=torch.uint8, device=device)
    args = [
        pts.data_ptr(), num, vs.data_ptr(), dv.data_ptr(), vs.shape[0], fc.data_ptr(), fc.shape[0],
        float(scale), mapped.data_ptr(), jac.data_ptr(), wsum.data_ptr(), flag.data_ptr(),
    ]  # fmt: skip
    _launch(lib, "mvc_jacobian", args, device)
    return mapped, jac, wsum, flag.bool()


def basis(points: Tensor, verts: Tensor, faces: Tensor, scale: float) -> tuple[Tensor, Tensor, Tensor]:
    """MVC weights φ and their gradients ∇φ of finite points, by the fused kernel (no surface fix-up).

    φ [V] is the same for every deformed cage of a source cage (μ'(x) = x + φ(x)·(C' − C)), so one
    pass gives what :func:`map_and_jacobian` gives for one displacement at a time.

    Args:
        points: [P, 3] float64 finite points.
        verts: [V, 3] float64 source cage; faces: [F, 3] int64.
        scale: the source cage's bounding-box diagonal.

    Returns:
        basis [P, 4, V] (row 0 φ, rows 1-3 ∂φ/∂x, ∂φ/∂y, ∂φ/∂z), wsum [P] (float64) and flag [P]
        bool: True where the kernel left the point to the PyTorch path (as :func:`map_and_jacobian`).
    """
    device = points.device
    lib = load(device)
    pts, vs, fc = _cage_inputs(points, verts, faces)
    num, num_v = pts.shape[0], vs.shape[0]
    out = torch.empty(num, 4, num_v, dtype=torch.float64, device=device)
    wsum = torch.empty(num, dtype=torch.float64, device=device)
    flag = torch.empty(num, dtype=torch.uint8, device=device)
    args = [
        pts.data_ptr(), num, vs.data_ptr(), num_v, fc.data_ptr(), fc.shape[0], float(scale),
        out.data_ptr(), wsum.data_ptr(), flag.data_ptr(),
    ]  # fmt: skip
    _launch(lib, "mvc_basis", args, device)
    return out, wsum, flag.bool()


def phi(points: Tensor, verts: Tensor, faces: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Normalised mean value coordinates by the kernel, as :func:`cagegs_ns.ops.mvc.mean_value_coordinates`
    computes them (vertex and face snapping included), plus what :func:`phi_vjp` needs.

    No host-device synchronisation: safe inside a CUDA graph capture once the library is loaded.

    Args:
        points: [P, 3] float64 points; verts: [V, 3] float64 cage; faces: [F, 3] int64, outward.

    Returns:
        phi [P, V], wsum [P] (W; 1 on the surface), wraw [P] (the sum of the row's weights before
        normalisation) and mode [P] int32 (-1: the MVC formula, -2: on a vertex, f >= 0: on face f).
    """
    device = points.device
    lib = load(device)
    pts, vs, fc = _cage_inputs(points, verts, faces)
    num, num_v, num_f = pts.shape[0], vs.shape[0], fc.shape[0]
    wf = torch.empty(num, num_f, 3, dtype=torch.float64, device=device)
    status = torch.empty(num, num_f, dtype=torch.uint8, device=device)
    out = torch.empty(num, num_v, dtype=torch.float64, device=device)
    wsum = torch.empty(num, dtype=torch.float64, device=device)
    wraw = torch.empty(num, dtype=torch.float64, device=device)
    mode = torch.empty(num, dtype=torch.int32, device=device)
    args = [
        pts.data_ptr(), num, vs.data_ptr(), num_v, fc.data_ptr(), num_f, wf.data_ptr(), status.data_ptr(),
        out.data_ptr(), wsum.data_ptr(), wraw.data_ptr(), mode.data_ptr(),
    ]  # fmt: skip
    _launch(lib, "mvc_phi", args, device)
    return out, wsum, wraw, mode


def phi_vjp(
    points: Tensor, verts: Tensor, faces: Tensor, phi_: Tensor, wraw: Tensor, mode: Tensor, grad_phi: Tensor
) -> Tensor:
    """Gradient [V, 3] of ``(grad_phi * phi).sum()`` with respect to the cage vertices, for the
    outputs of :func:`phi` (same points, cage and faces). Deterministic: per point-face pair the
    kernel writes nine partial derivatives, which are summed in a fixed order."""
    device = points.device
    lib = load(device)
    pts, vs, fc = _cage_inputs(points, verts, faces)
    num, num_v, num_f = pts.shape[0], vs.shape[0], fc.shape[0]
    g = grad_phi.detach().to(torch.float64).contiguous()
    gpair = torch.empty(num, num_f, 9, dtype=torch.float64, device=device)
    args = [
        pts.data_ptr(), num, vs.data_ptr(), num_v, fc.data_ptr(), num_f, phi_.data_ptr(), wraw.data_ptr(),
        mode.data_ptr(), g.data_ptr(), gpair.data_ptr(),
    ]  # fmt: skip
    _launch(lib, "mvc_phi_vjp", args, device)
    per_corner = gpair.sum(0).reshape(num_f * 3, 3)  # [(face, corner), xyz]
    incidence = fc.reshape(-1)[:, None] == torch.arange(num_v, device=device)[None, :]
    return incidence.to(torch.float64).T @ per_corner


def patch_terms(
    deformed: Tensor, idx: Tensor, normals: Tensor, offsets: Tensor, bend_weight: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Cage learning's per-point patch terms by the kernel, with their gradients.

    For every point p: ``normal[p] = 1 - |cos|`` between the PCA normal of its deformed patch
    (``deformed[idx[p]]``, refined by two inverse-iteration steps as
    :func:`cagegs_ns.cage.losses.normal_loss` does on CUDA) and ``normals[p]``, and
    ``p2f[p] = (|o| - d)^2 + bend_weight * relu(d - |o|)^2`` with d the distance of
    ``deformed[p]`` to its deformed patch's PCA plane and o = ``offsets[p]``
    (:func:`cagegs_ns.cage.losses.point_to_surface_loss` before its mean).

    Args:
        deformed: [P, 3] float64 deformed samples; idx: [P, k] int64 patch indices;
        normals: [P, 3] float64 source normals; offsets: [P] float64 source plane offsets.

    Returns:
        normal [P], p2f [P] and tangents [P, k + 1, 3, 2]: the gradient of each point's two
        terms with respect to its k neighbours (slots 0..k-1) and to the point itself (slot k).
    """
    device = deformed.device
    lib = load(device)
    d = deformed.detach().to(torch.float64).contiguous()
    ix = idx.detach().to(device=device, dtype=torch.int64).contiguous()
    nr = normals.detach().to(device=device, dtype=torch.float64).contiguous()
    off = offsets.detach().to(device=device, dtype=torch.float64).contiguous()
    num, k = ix.shape
    normal = torch.empty(num, dtype=torch.float64, device=device)
    p2f = torch.empty(num, dtype=torch.float64, device=device)
    tangents = torch.empty(num, k + 1, 3, 2, dtype=torch.float64, device=device)
    args = [
        d.data_ptr(), num, ix.data_ptr(), k, nr.data_ptr(), off.data_ptr(), float(bend_weight),
        normal.data_ptr(), p2f.data_ptr(), tangents.data_ptr(),
    ]  # fmt: skip
    _launch(lib, "patch_terms", args, device)
    return normal, p2f, tangents
