"""Gaussian-splat PLY reading and writing (cagegs_ns.io.ply)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from cagegs_ns.io.ply import (
    SH_C0,
    gaussian_ply_property_names,
    is_gaussian_ply,
    ply_kind,
    read_gaussian_ply,
    write_compressed_gaussian_ply,
    write_gaussian_ply,
)
from cagegs_ns.types import Splats


def random_splats(n: int, sh_degree: int, seed: int = 0) -> Splats:
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2
    return Splats(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        scales=torch.rand(n, 3, generator=g) * -4 - 1,
        opacities=torch.randn(n, 1, generator=g) * 2,
        features_dc=torch.rand(n, 3, generator=g) * 3 - 1.5,
        features_rest=(torch.rand(n, k - 1, 3, generator=g) - 0.5) * 0.6,
    )


def assert_splats_equal(a: Splats, b: Splats, atol: float = 0.0) -> None:
    for name, t in a.as_dict().items():
        torch.testing.assert_close(getattr(b, name), t, atol=atol, rtol=0, msg=name)


def _write_vertex_ply(path, columns: dict[str, np.ndarray], text: bool = False, extra_elements=()) -> None:
    arr = np.empty(len(next(iter(columns.values()))), dtype=[(k, v.dtype.str) for k, v in columns.items()])
    for k, v in columns.items():
        arr[k] = v
    PlyData([PlyElement.describe(arr, "vertex"), *extra_elements], text=text).write(str(path))


def _trainer_columns(s: Splats, dtype=np.float32) -> dict[str, np.ndarray]:
    """Naive reference of the 3DGS trainer layout: one column per property (f_rest channel-major)."""
    cols: dict[str, np.ndarray] = {}
    for i, a in enumerate("xyz"):
        cols[a] = s.means[:, i].numpy().astype(dtype)
    for i in range(3):
        cols[f"f_dc_{i}"] = s.features_dc[:, i].numpy().astype(dtype)
    km1 = s.features_rest.shape[1]
    for c in range(3):
        for k in range(km1):
            cols[f"f_rest_{c * km1 + k}"] = s.features_rest[:, k, c].numpy().astype(dtype)
    cols["opacity"] = s.opacities[:, 0].numpy().astype(dtype)
    for i in range(3):
        cols[f"scale_{i}"] = s.scales[:, i].numpy().astype(dtype)
    for i in range(4):
        cols[f"rot_{i}"] = s.quats[:, i].numpy().astype(dtype)
    return cols


# ---------------------------------------------------------------------- writer + reader round trips


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_write_read_round_trip_exact(tmp_path, sh_degree):
    s = random_splats(257, sh_degree, seed=sh_degree)
    path = write_gaussian_ply(tmp_path / "a.ply", s)
    back = read_gaussian_ply(path)
    assert back.sh_degree == sh_degree and back.num == 257
    assert_splats_equal(s, back)
    assert ply_kind(path) == "gaussian" and is_gaussian_ply(path)


@pytest.mark.parametrize("sh_degree", [0, 3])
def test_written_layout_is_ns_export_layout(tmp_path, sh_degree):
    s = random_splats(40, sh_degree, seed=1)
    path = write_gaussian_ply(tmp_path / "a.ply", s)
    ply = PlyData.read(str(path))
    assert [e.name for e in ply.elements] == ["vertex"]
    props = ply["vertex"].properties
    assert [p.name for p in props] == gaussian_ply_property_names(sh_degree)
    assert all(p.val_dtype in ("f4", "<f4", "float32") or np.dtype(p.val_dtype) == np.float32 for p in props)
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    assert header.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert b"comment Vertical Axis: z\n" in header
    assert len(body) == 40 * len(props) * 4
    expect_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    assert sum(p.name.startswith("f_rest_") for p in props) == expect_rest
    np.testing.assert_array_equal(ply["vertex"]["nx"], 0)


def test_body_matches_nerfstudio_exporter_bytes(tmp_path):
    """Our body equals, byte for byte, what nerfstudio's ExportGaussianSplat.write_ply writes."""
    exporter = pytest.importorskip("nerfstudio.scripts.exporter")
    from collections import OrderedDict

    s = random_splats(30, 3, seed=2)
    n = s.num
    m = OrderedDict()
    pos = s.means.numpy()
    m["x"], m["y"], m["z"] = pos[:, 0], pos[:, 1], pos[:, 2]
    for a in ("nx", "ny", "nz"):
        m[a] = np.zeros(n, dtype=np.float32)
    for i in range(3):
        m[f"f_dc_{i}"] = s.features_dc.numpy()[:, i, None]
    rest = s.features_rest.transpose(1, 2).contiguous().numpy().reshape(n, -1)
    for i in range(rest.shape[1]):
        m[f"f_rest_{i}"] = rest[:, i, None]
    m["opacity"] = s.opacities.numpy()
    for i in range(3):
        m[f"scale_{i}"] = s.scales.numpy()[:, i, None]
    for i in range(4):
        m[f"rot_{i}"] = s.quats.numpy()[:, i, None]
    exporter.ExportGaussianSplat.write_ply(str(tmp_path / "ns.ply"), n, m)
    write_gaussian_ply(tmp_path / "ours.ply", s)
    ns_header, ns_body = (tmp_path / "ns.ply").read_bytes().split(b"end_header\n", 1)
    our_header, our_body = (tmp_path / "ours.ply").read_bytes().split(b"end_header\n", 1)
    assert our_body == ns_body

    def no_comments(h):
        return [ln for ln in h.split(b"\n") if not ln.startswith(b"comment Generated")]

    assert no_comments(our_header) == no_comments(ns_header)


@pytest.mark.parametrize("text", [False, True])
@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_reads_any_order_float64_ascii_with_extra_properties(tmp_path, sh_degree, text):
    s = random_splats(20, sh_degree, seed=3)
    cols = _trainer_columns(s, np.float64)
    cols["nx"] = np.ones(20)
    cols["red"] = np.full(20, 7, dtype=np.uint8)
    names = list(cols)
    order = np.random.default_rng(sh_degree).permutation(len(names))
    _write_vertex_ply(tmp_path / "a.ply", {names[i]: cols[names[i]] for i in order}, text=text)
    back = read_gaussian_ply(tmp_path / "a.ply")
    assert back.means.dtype == torch.float32
    # float64 in the file, float32 out: equal to the float32 cast of the float64 values
    ref = Splats(**{k: v.double().float() for k, v in s.as_dict().items()})
    atol = 1e-6 if text else 0.0  # ascii prints with limited digits
    assert_splats_equal(ref, back, atol=atol)


@pytest.mark.parametrize("byte_order", ["<", ">"])
@pytest.mark.parametrize("sh_degree", [0, 3])
def test_reads_any_order_float32_exactly(tmp_path, sh_degree, byte_order):
    """float32 properties in any order and either byte order (little-endian files read through one
    float32 view, others field by field): the stored values, bit for bit, in contiguous tensors."""
    s = random_splats(50, sh_degree, seed=4)
    cols = {k: v.astype(byte_order + "f4") for k, v in _trainer_columns(s).items()}
    names = list(cols)
    order = np.random.default_rng(7).permutation(len(names))
    _write_vertex_ply(tmp_path / "a.ply", {names[i]: cols[names[i]] for i in order})
    back = read_gaussian_ply(tmp_path / "a.ply")
    for name, t in s.as_dict().items():
        got = getattr(back, name)
        assert got.dtype == torch.float32 and got.is_contiguous(), name
        assert torch.equal(got, t), name


def test_f_rest_is_channel_major(tmp_path):
    n, km1 = 3, 15
    cols = _trainer_columns(random_splats(n, 3))
    for c in range(3):
        for k in range(km1):
            cols[f"f_rest_{c * km1 + k}"] = np.full(n, 100 * c + k, dtype=np.float32)
    _write_vertex_ply(tmp_path / "a.ply", cols)
    rest = read_gaussian_ply(tmp_path / "a.ply").features_rest
    for c in range(3):
        for k in range(km1):
            assert torch.all(rest[:, k, c] == 100 * c + k)


# Digests of what the writers wrote before they went through plyfile (the package at version 0.1.0).
_WRITTEN_BEFORE = {
    ("plain", 0): "6f2e899c73fdbcba9f82e03805101e71e325cd54b37359730fecfee65e264f8d",
    ("plain", 3): "d17ef6a965a5092d8696f9c8b18700801bdfd5ddfdb03f7129c05ecee78ff663",
    ("compressed", 0): "5270c5eb97743e52d65d223c7bfe2b16f14056a0c1975c3730b745e6a40403a2",
    ("compressed", 2): "3e5d5591127270645c60f8a68de3bd8cb29a15d351851ea2519f84f8e19d53d5",
}


@pytest.mark.parametrize("layout, sh_degree", sorted(_WRITTEN_BEFORE))
def test_written_bytes_are_unchanged(tmp_path, layout, sh_degree):
    import hashlib

    from cagegs_ns import __version__

    if layout == "plain":
        path = write_gaussian_ply(tmp_path / "a.ply", random_splats(37, sh_degree, seed=5))
    else:
        path = write_compressed_gaussian_ply(tmp_path / "a.ply", random_splats(300, sh_degree, seed=6))
    raw = path.read_bytes().replace(f"cagegs_ns {__version__}\n".encode(), b"cagegs_ns 0.1.0\n", 1)
    assert hashlib.sha256(raw).hexdigest() == _WRITTEN_BEFORE[(layout, sh_degree)]


# ---------------------------------------------------------------------- errors and kinds


def test_missing_properties_are_named(tmp_path):
    _write_vertex_ply(tmp_path / "pts.ply", {a: np.zeros(4, dtype=np.float32) for a in "xyz"})
    with pytest.raises(ValueError, match=r"lacks properties \['f_dc_0', 'f_dc_1'"):
        read_gaussian_ply(tmp_path / "pts.ply")
    cols = _trainer_columns(random_splats(4, 0))
    del cols["rot_3"], cols["opacity"]
    _write_vertex_ply(tmp_path / "b.ply", cols)
    with pytest.raises(ValueError, match=r"lacks properties \['opacity', 'rot_3'\]"):
        read_gaussian_ply(tmp_path / "b.ply")


def test_bad_f_rest_counts(tmp_path):
    cols = _trainer_columns(random_splats(4, 1))  # 9 f_rest
    del cols["f_rest_8"]
    _write_vertex_ply(tmp_path / "a.ply", cols)
    with pytest.raises(ValueError, match="8 f_rest_\\* properties; expected 0, 9, 24 or 45"):
        read_gaussian_ply(tmp_path / "a.ply")
    cols = _trainer_columns(random_splats(4, 1))
    del cols["f_rest_3"]
    _write_vertex_ply(tmp_path / "b.ply", cols)
    with pytest.raises(ValueError, match=r"not contiguous \(missing f_rest_\[3\]\)"):
        read_gaussian_ply(tmp_path / "b.ply")


def test_not_a_ply(tmp_path):
    (tmp_path / "x.ply").write_text("hello\n")
    with pytest.raises(ValueError, match="not a PLY file"):
        read_gaussian_ply(tmp_path / "x.ply")
    with pytest.raises(ValueError, match="not a PLY file"):
        ply_kind(tmp_path / "x.ply")
    assert not is_gaussian_ply(tmp_path / "x.ply")
    with pytest.raises(FileNotFoundError):
        is_gaussian_ply(tmp_path / "missing.ply")


def test_ply_kinds(tmp_path):
    import trimesh

    trimesh.creation.box().export(tmp_path / "mesh.ply")
    assert ply_kind(tmp_path / "mesh.ply") == "mesh"
    assert not is_gaussian_ply(tmp_path / "mesh.ply")
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(tmp_path / "pts.ply")
    assert ply_kind(tmp_path / "pts.ply") == "points"
    write_compressed_gaussian_ply(tmp_path / "c.ply", random_splats(10, 1))
    assert ply_kind(tmp_path / "c.ply") == "compressed_gaussian" and is_gaussian_ply(tmp_path / "c.ply")
    with pytest.raises(ValueError, match="lacks properties"):
        read_gaussian_ply(tmp_path / "mesh.ply")


# ---------------------------------------------------------------------- compressed layout


def _check_compressed_error(s: Splats, back: Splats) -> None:
    """Decoded values are within half a quantisation step of the chunk ranges (naive per-chunk loop)."""
    n = s.num
    for c0 in range(0, n, 256):
        sl = slice(c0, min(n, c0 + 256))
        for name, bits in (("means", (11, 10, 11)), ("scales", (11, 10, 11))):
            ref, got = getattr(s, name)[sl].double(), getattr(back, name)[sl].double()
            rng = ref.max(0).values - ref.min(0).values
            step = rng / torch.tensor([2.0**b - 1 for b in bits], dtype=torch.float64)
            assert torch.all((got - ref).abs() <= step / 2 + 1e-6 * (1 + ref.abs())), name
        rgb = s.features_dc[sl].double() * SH_C0 + 0.5
        rgb_back = back.features_dc[sl].double() * SH_C0 + 0.5
        step = (rgb.max(0).values - rgb.min(0).values) / 255
        assert torch.all((rgb_back - rgb).abs() <= step / 2 + 1e-6)
    alpha, alpha_back = torch.sigmoid(s.opacities.double()), torch.sigmoid(back.opacities.double())
    assert torch.all((alpha_back - alpha).abs() <= 0.5 / 255 + 1e-6)
    q = torch.nn.functional.normalize(s.quats.double(), dim=1)
    qb = back.quats.double()
    torch.testing.assert_close(qb.norm(dim=1), torch.ones(n, dtype=torch.float64))
    err = torch.minimum((qb - q).abs().amax(1), (qb + q).abs().amax(1))
    assert err.max() < 1.5e-3  # three 10-bit components over [-1/sqrt2, 1/sqrt2], then renormalised
    if s.features_rest.numel():
        ref = s.features_rest.double().clamp(-4, 4)
        assert torch.all((back.features_rest.double() - ref).abs() <= 8 / 256 + 1e-6)


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_compressed_round_trip_within_quantisation(tmp_path, sh_degree):
    s = random_splats(600, sh_degree, seed=10 + sh_degree)  # 3 chunks, the last one partial
    path = write_compressed_gaussian_ply(tmp_path / "c.ply", s)
    back = read_gaussian_ply(path)
    assert back.num == 600 and back.sh_degree == sh_degree
    _check_compressed_error(s, back)
    # decode -> encode -> decode is stable
    again = read_gaussian_ply(write_compressed_gaussian_ply(tmp_path / "d.ply", back))
    for name in ("means", "scales", "features_dc", "opacities", "features_rest"):
        torch.testing.assert_close(getattr(again, name), getattr(back, name), atol=1e-6, rtol=0)


def test_compressed_chunk_count_checked(tmp_path):
    write_compressed_gaussian_ply(tmp_path / "c.ply", random_splats(300, 0))
    ply = PlyData.read(str(tmp_path / "c.ply"))
    chunk = PlyElement.describe(ply["chunk"].data[:1], "chunk")
    PlyData([chunk, ply["vertex"]]).write(str(tmp_path / "bad.ply"))
    with pytest.raises(ValueError, match="1 chunks for 300 Gaussians; expected 2"):
        read_gaussian_ply(tmp_path / "bad.ply")


# ---------------------------------------------------------------------- the real files


def _plausible(s: Splats) -> None:
    for name, t in s.as_dict().items():
        assert torch.isfinite(t).all(), name
    assert torch.all(s.quats.norm(dim=1) > 1e-3)
    alpha = torch.sigmoid(s.opacities)
    assert torch.all((alpha > 0) & (alpha < 1))
    assert torch.all(s.scales < 10)


def test_real_trainer_sh3(shared_data, tmp_path):
    path = shared_data / "gaussians" / "format_fixture_3dgs_trainer_sh3_iter7000.ply"
    assert ply_kind(path) == "gaussian"
    s = read_gaussian_ply(path)
    assert s.num == 9080 and s.sh_degree == 3
    _plausible(s)
    ply = PlyData.read(str(path))
    np.testing.assert_array_equal(s.means[:, 1].numpy(), ply["vertex"]["y"])
    np.testing.assert_array_equal(s.features_rest[:, 2, 1].numpy(), ply["vertex"]["f_rest_17"])  # c=1, k=2
    # Gaussians are small compared with the scene (a scene ~1000 units across)
    q = torch.quantile(s.means, torch.tensor([0.05, 0.95]), dim=0)
    extent = (q[1] - q[0]).max()
    assert extent > 0 and s.scales.exp().amax(1).median() < 0.1 * extent
    back = read_gaussian_ply(write_gaussian_ply(tmp_path / "a.ply", s))
    assert_splats_equal(s, back)


def test_real_mipsplatting_sh0(shared_data, tmp_path):
    path = shared_data / "gaussians" / "donut_mipsplatting_sh0.ply"
    s = read_gaussian_ply(path)
    assert s.num == 45624 and s.sh_degree == 0 and s.features_rest.shape == (45624, 0, 3)
    _plausible(s)
    extent = s.means.max(0).values - s.means.min(0).values
    assert torch.all((extent > 0.05) & (extent < 1.0))  # a donut ~0.2 units across
    back = read_gaussian_ply(write_gaussian_ply(tmp_path / "a.ply", s))
    assert_splats_equal(s, back)


def test_real_compressed_guitar(shared_data, tmp_path):
    path = shared_data / "gaussians" / "guitar.compressed.ply"
    assert ply_kind(path) == "compressed_gaussian" and is_gaussian_ply(path)
    s = read_gaussian_ply(path)
    assert s.num == 90854 and s.sh_degree == 0
    _plausible(s)
    torch.testing.assert_close(s.quats.norm(dim=1), torch.ones(s.num), atol=1e-6, rtol=0)
    ply = PlyData.read(str(path))
    chunk = ply["chunk"].data
    assert len(chunk) == math.ceil(s.num / 256)
    lo = torch.tensor(np.stack([chunk["min_x"], chunk["min_y"], chunk["min_z"]], 1)).min(0).values
    hi = torch.tensor(np.stack([chunk["max_x"], chunk["max_y"], chunk["max_z"]], 1)).max(0).values
    assert torch.all(s.means >= lo - 1e-6) and torch.all(s.means <= hi + 1e-6)
    assert torch.all((hi - lo) < 20)
    alpha = torch.sigmoid(s.opacities.double())
    assert alpha.min() >= 0.5 / 255 - 1e-9 and alpha.max() <= 1 - 0.5 / 255 + 1e-9
    rgb = s.features_dc.double() * SH_C0 + 0.5  # colours lie within the chunks' colour ranges
    c_lo = torch.tensor(np.stack([chunk["min_r"], chunk["min_g"], chunk["min_b"]], 1)).double()
    c_hi = torch.tensor(np.stack([chunk["max_r"], chunk["max_g"], chunk["max_b"]], 1)).double()
    chunk_of = torch.arange(s.num) // 256
    assert torch.all(rgb >= c_lo[chunk_of] - 1e-6) and torch.all(rgb <= c_hi[chunk_of] + 1e-6)
    assert ((rgb > -0.25) & (rgb < 1.25)).double().mean() > 0.99

    # re-quantisation: our encoder reproduces the file's packed words (the largest rotation
    # component may flip between two near-equal ones: then within one 10-bit step)
    again_path = write_compressed_gaussian_ply(tmp_path / "again.ply", s)
    again = PlyData.read(str(again_path))
    for name in ("packed_position", "packed_scale", "packed_color"):
        np.testing.assert_array_equal(again["vertex"][name], ply["vertex"][name], err_msg=name)
    same_rot = again["vertex"]["packed_rotation"] == ply["vertex"]["packed_rotation"]
    assert same_rot.mean() > 0.99
    back = read_gaussian_ply(again_path)
    err = torch.minimum((back.quats - s.quats).abs().amax(1), (back.quats + s.quats).abs().amax(1))
    assert err.max() < 1.5e-3
    assert_splats_equal(s.replace(quats=back.quats), back)
    # and the plain layout holds the decoded values exactly
    assert_splats_equal(s, read_gaussian_ply(write_gaussian_ply(tmp_path / "plain.ply", s)))
