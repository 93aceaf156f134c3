"""Helpers of ``scene_capture.sh``: find an object's box in a trained capture, squash a cage, check
and render the deformed runs.

Usage (each prints what it did; see scene_capture.sh for the whole sequence):
    python benchmarks/gpu/scene_capture.py find-box RUN/config.yml DATA OUT/box.json [--pick tallest]
    python benchmarks/gpu/scene_capture.py squash-cage CAGE.obj BOX.json OUT.obj [--up 0.6 --wide 1.25]
    python benchmarks/gpu/scene_capture.py check SRC/config.yml BOX.json OUT.json --run label=config.yml ...
    python benchmarks/gpu/scene_capture.py render BOX.json OUT_PREFIX --run label=config.yml ... (CUDA)

The box is found in the model's frame (the frame of the checkpoint's means, i.e. the dataparser's
transformed frame, so the values go to ``--obb-*`` and to ns-export unchanged), as follows:

1. the training cameras' poses (transforms.json) are brought into the model frame with the run's
   ``dataparser_transforms.json`` (c2w' = transform @ c2w, translation x scale); the point closest
   to all their optical axes (least squares) is where the capture looks;
2. opaque Gaussians (sigmoid(opacity) > 0.5) in the axis-aligned cube of half-side 0.3 x the median
   camera distance are the neighbourhood; the cube stands on the support under the look-at point
   (the densest thin layer of the column over it, in the cube's lower quarter: cameras circling
   objects often aim under the support's surface); its support plane is found like
   ``ns-cage-deform`` does (RANSAC on a dense layer, normal within 30° of +z, nerfstudio's up), with
   inlier distances from 0.5 % to 4 % of the neighbourhood's height tried in turn (a soft support
   such as a mattress is a thick layer); when none of them finds one (a support whose edge runs
   through the cube), the densest thin layer within 30° of level below the cube's centre;
3. the Gaussians above the support layer are grouped into connected clusters (k-NN spacing graph);
   clusters of at least 300 Gaussians that stand on the support (their lowest points reach down to
   it; a floater hovers) are objects; ``--pick round`` takes the one whose footprint is
   most round (the apple), ``elongated`` the most elongated one (the banana), ``largest`` the largest;
   for ``round`` and ``tallest`` the clusters are also found above higher cuts, where objects that
   touch lower down come apart; ``tallest`` takes the cluster of the highest cut (the top of the
   tallest object: the apple, which the banana curled round it touches up to the banana's own
   height, where a round-looking footprint can still hold both);
4. the box: z along the plane normal, x along the cluster's main horizontal axis, 1.4 x the cluster's
   horizontal extent, from 0.25 x its height under the support plane to 0.25 x its height above its
   top; written as ``--obb-center/--obb-rotation/--obb-scale`` values (rotation as roll-pitch-yaw).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from cagegs_ns.select import AxisBox, OrientedBox, SupportPlane, fit_support_plane, matrix_to_rpy

NEIGHBOURHOOD = 0.3
"""Half the side of the cube around the look-at point searched for the support and the objects, as
a fraction of the median camera distance."""

CUT_LEVELS = (0.1, 0.3, 0.5, 0.7)
"""Cuts above the support (fractions of the objects' 95th-percentile height) over which the clusters
are found: the lowest for every pick, all of them for ``round`` and ``tallest`` (touching objects
come apart higher up; for ``round`` the roundest cluster of any cut wins, the lowest cut on a tie)."""

CLUSTER_FIELDS = ("id", "count", "cut", "elongation", "centre", "distance")

SUPPORT_THRESHOLDS = (0.005, 0.01, 0.02, 0.04)
"""RANSAC inlier distances tried in turn for the support plane (fractions of the neighbourhood's
height): the first that finds a plane is used."""


def _ckpt_splats(config: Path):
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config))
    return splats


def model_frame_cameras(run_dir: Path, data: Path) -> np.ndarray:
    """[C, 4, 4] camera-to-world matrices of transforms.json in the model's frame."""
    meta = json.loads((data / "transforms.json").read_text())
    dp = json.loads((run_dir / "dataparser_transforms.json").read_text())
    t = np.eye(4)
    t[:3, :4] = np.asarray(dp["transform"], dtype=np.float64)
    out = []
    for frame in meta["frames"]:
        c2w = t @ np.asarray(frame["transform_matrix"], dtype=np.float64)
        c2w[:3, 3] *= float(dp["scale"])
        out.append(c2w)
    return np.stack(out)


def look_at_point(c2w: np.ndarray) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis (OpenGL: looks along -z)."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for m in c2w:
        d = -m[:3, 2] / np.linalg.norm(m[:3, 2])
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ m[:3, 3]
    return np.linalg.solve(a, b)


def neighbourhood(c2w: np.ndarray) -> tuple[np.ndarray, float]:
    """The cameras' look-at point and the half-side of the cube around it that find-box searches
    (:data:`NEIGHBOURHOOD` x the median camera distance to it)."""
    centre = look_at_point(c2w)
    return centre, NEIGHBOURHOOD * float(np.median(np.linalg.norm(c2w[:, :3, 3] - centre, axis=1)))


def _clusters(points: np.ndarray, k: int = 8, factor: float = 3.0) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    dist, _ = tree.query(points, k=k + 1)
    eps = factor * float(np.median(dist[:, k]))
    pairs = tree.query_pairs(eps, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels


def _cap_directions(max_tilt_deg: float, count: int) -> np.ndarray:
    """[K, 3] unit vectors spread evenly (Fibonacci) over the cap within max_tilt_deg of +z."""
    k = np.arange(count) + 0.5
    cos_min = math.cos(math.radians(max_tilt_deg))
    z = 1.0 - (1.0 - cos_min) * k / count
    r = np.sqrt(1.0 - z * z)
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def densest_layer(
    pts: np.ndarray,
    centre: np.ndarray,
    half: float,
    max_tilt_deg: float = 30.0,
    bin_fraction: float = 0.01,
    min_fraction: float = 0.05,
    below_centre: bool = True,
) -> SupportPlane | None:
    """The support as the densest thin layer of the neighbourhood, or None.

    A Hough search: for directions within ``max_tilt_deg`` of +z, the heights of the points along
    the direction are binned (bins of ``bin_fraction`` x the cube's side); the direction and bin with
    the most points win, and the plane is refitted by least squares on the points within two bins of
    it. Unlike the RANSAC fit it does not ask the support to reach across the neighbourhood, so a
    support that ends inside it (the edge of a mattress, of a table) is still found; it asks that the
    layer hold at least ``min_fraction`` of the points and (``below_centre``) lie below ``centre``.
    Heights are binned within two half-sides of ``centre``; points further along a direction are
    not counted for it.
    """
    rel = pts - centre
    width = bin_fraction * 2 * half
    best = (0, None, 0.0)
    for d in _cap_directions(max_tilt_deg, 600):
        bins = np.floor((rel @ d + half * 2) / width).astype(np.int64)
        counts = np.bincount(bins[(bins >= 0) & (bins * width < 4 * half)])
        if counts.size == 0:
            continue
        i = int(counts.argmax())
        if counts[i] > best[0]:
            best = (int(counts[i]), d, (i + 0.5) * width - half * 2)
    count, d, level = best
    if d is None or count < min_fraction * len(pts) or (below_centre and level > 0):
        return None
    near = np.abs(rel @ d - level) < 2 * width
    layer = pts[near]
    mean = layer.mean(0)
    normal = np.linalg.svd(layer - mean, full_matrices=False)[2][2]
    normal = normal if normal[2] > 0 else -normal
    offset = float(mean @ normal)
    resid = layer @ normal - offset
    mad = float(np.median(np.abs(resid - np.median(resid))))
    tolerance = max(width, 3 * 1.4826 * mad)
    axis = "+z"
    return SupportPlane(torch.from_numpy(normal.copy()), offset, tolerance, int(near.sum()), axis)


def _stands(heights: np.ndarray, floor_cut: float, reach: float = 0.2) -> bool:
    """Whether a cluster (its heights above the support) stands on the support: its lowest
    percentile lies within ``reach`` x its height span of the cut under the clusters."""
    low, top = float(np.quantile(heights, 0.01)), float(heights.max())
    return low <= floor_cut + reach * max(top - floor_cut, 0.0)


def over_support(pts: np.ndarray, look_at: np.ndarray, half: float, c2w: np.ndarray) -> np.ndarray:
    """The centre of the searched cube: half a half-side above the support under the look-at point,
    so the support lies in the cube's lower quarter and the objects on it fit above. The support is
    the densest thin layer (:func:`densest_layer`) of the column over the look-at point's square,
    from two half-sides below it to the lowest camera; the look-at point itself when none is found.
    (Cameras circling objects often aim below the support's surface, and a cube around that point
    holds only the support's top and clips the objects.)"""
    rel = pts - look_at
    lowest_camera = float(c2w[:, 2, 3].min()) - look_at[2]
    column = (np.abs(rel[:, :2]) < half).all(1) & (rel[:, 2] > -2 * half) & (rel[:, 2] < lowest_camera)
    plane = densest_layer(pts[column], look_at, half, below_centre=False)
    if plane is None:
        return look_at
    n = plane.normal.numpy()
    foot = look_at - (float(look_at @ n) - plane.offset) * n
    return foot + 0.5 * half * n


def find_box(means: np.ndarray, opac_logit: np.ndarray, c2w: np.ndarray, pick: str = "round") -> dict:
    """The box of one object on the capture's support (see the module docstring)."""
    centre, half = neighbourhood(c2w)
    opaque = 1.0 / (1.0 + np.exp(-opac_logit)) > 0.5
    finite = np.isfinite(means).all(1)
    safe = np.where(finite[:, None], means, 0.0)
    centre = over_support(safe[opaque & finite], centre, half, c2w)
    near = opaque & finite & (np.abs(safe - centre) < half).all(1)
    pts = means[near]
    if len(pts) < 500:
        raise SystemExit(
            f"only {len(pts)} opaque Gaussians within {half:.3g} of the cube's centre over the support"
        )
    # the neighbourhood is a cube (not a ball): a support under the objects then reaches across it
    region = AxisBox(tuple(centre - half), tuple(centre + half))
    plane = None
    for threshold in SUPPORT_THRESHOLDS:  # a capture's support layer can be thick (a soft mattress)
        plane = fit_support_plane(
            torch.from_numpy(pts), region, up="z", threshold=threshold, low_fraction=0.7
        )
        if plane is not None:
            break
    if plane is None:  # e.g. a support that ends inside the cube (a mattress's edge, a table's)
        plane = densest_layer(pts, centre, half)
        threshold = "densest layer"
    if plane is None:
        raise SystemExit(
            f"no support plane near the look-at point ({len(pts)} opaque Gaussians within {half:.3g}; "
            f"RANSAC thresholds {SUPPORT_THRESHOLDS} of the neighbourhood's height and the densest-layer "
            "search all failed)"
        )
    n = plane.normal.numpy()
    h = pts @ n - plane.offset
    band = (h > 2 * plane.tolerance) & (h < half)
    # Leave out the lowest tenth of the objects' heights: objects touching each other or bumps of
    # the support connect there. Objects that touch higher up (a banana curled round an apple) come
    # apart only further up: the clusters are also found above higher cuts (CUT_LEVELS), where the
    # taller object stands alone.
    top = float(np.quantile(h[band], 0.95)) if band.any() else 0.0
    floor_cut = max(2 * plane.tolerance, CUT_LEVELS[0] * top)
    # the frame: z = plane normal, x along a horizontal axis
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    ex = ref - (ref @ n) * n
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    described = []
    for level, fraction in enumerate(CUT_LEVELS if pick in ("round", "tallest") else CUT_LEVELS[:1]):
        cut = max(floor_cut, fraction * top)
        keep = band & (h > cut)
        if keep.sum() < 300:
            break
        above, h_above = pts[keep], h[keep]
        labels = _clusters(above)
        ids, counts = np.unique(labels, return_counts=True)
        objects = [i for i, c in zip(ids, counts, strict=True) if c >= 300]
        # An object stands on the support (or on the cut): its lowest points reach down to it (a
        # floater, however dense and round, hovers above it). Clusters that do not stand are only
        # used when none does, and only above the lowest cut.
        standing = [i for i in objects if _stands(h_above[labels == i], cut)]
        objects = standing or (objects if level == 0 else [])
        for i in objects:
            c = above[labels == i]
            mean = c.mean(0)
            uv = np.stack([c @ ex, c @ ey], 1)
            cov = np.cov((uv - uv.mean(0)).T)
            evals, evecs = np.linalg.eigh(cov)
            described.append(
                {
                    "id": len(described),
                    "count": int(len(c)),
                    "cut": float(cut),
                    "elongation": float(math.sqrt(evals[1] / max(evals[0], 1e-30))),
                    "axis": evecs[:, 1],
                    "points": c,
                    "centre": mean.tolist(),
                    "distance": float(np.linalg.norm(mean - centre)),
                }
            )
    if not described:
        raise SystemExit("no object cluster above the support plane")
    if pick == "largest":
        chosen = max(described, key=lambda d: d["count"])
    elif pick == "tallest":  # the largest cluster of the highest cut that has one
        chosen = max(described, key=lambda d: (d["cut"], d["count"]))
    elif pick == "elongated":
        chosen = max(described, key=lambda d: d["elongation"])
    else:
        chosen = min(described, key=lambda d: d["elongation"])
    ax = chosen["axis"][0] * ex + chosen["axis"][1] * ey
    ax /= np.linalg.norm(ax)
    rot = np.stack([ax, np.cross(n, ax), n], 1)
    c = chosen["points"]
    local = c @ rot
    lo, hi = local.min(0), local.max(0)
    height = hi[2] - plane.offset  # the cluster was cut above floor_cut: its base is the plane
    lo_z = plane.offset - 0.25 * height
    hi_z = hi[2] + 0.25 * height
    mid_xy = 0.5 * (lo[:2] + hi[:2])
    size_xy = 1.4 * (hi[:2] - lo[:2])
    centre_local = np.array([mid_xy[0], mid_xy[1], 0.5 * (lo_z + hi_z)])
    box = {
        "center": (rot @ centre_local).tolist(),
        "rotation": list(matrix_to_rpy(rot)),
        "scale": [float(size_xy[0]), float(size_xy[1]), float(hi_z - lo_z)],
    }
    check = OrientedBox.from_flags(box["center"], box["rotation"], box["scale"]).rotation_matrix.numpy()
    assert np.allclose(check, rot, atol=1e-9), "rpy round trip"
    return {
        **box,
        "flags": OrientedBox.from_flags(box["center"], box["rotation"], box["scale"]).describe(),
        "look_at": centre.tolist(),
        "support_plane": plane.as_json(),
        "support_threshold": threshold,
        "object_height": float(height),
        "picked": {k: v for k, v in chosen.items() if k in CLUSTER_FIELDS},
        "clusters": [{k: v for k, v in d.items() if k in CLUSTER_FIELDS} for d in described],
    }


def plot_box(means: np.ndarray, opac_logit: np.ndarray, box: dict, path: Path) -> None:
    """Top and side views of the opaque Gaussians near the box, the box's outline drawn in."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obb = OrientedBox.from_flags(box["center"], box["rotation"], box["scale"])
    rot, c, half = obb.rotation_matrix.numpy(), np.asarray(box["center"]), obb.size.numpy() / 2
    local = (means - c) @ rot
    keep = (1.0 / (1.0 + np.exp(-opac_logit)) > 0.5) & (np.abs(local) < 3 * half).all(1)
    inside = obb.within(torch.from_numpy(means).float()).numpy()
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, (i, j), name in zip(axes, ((0, 1), (0, 2)), ("top (box x, y)", "side (box x, z)"), strict=True):
        for sel, colour in ((keep & ~inside, "0.6"), (keep & inside, "tab:red")):
            ax.scatter(local[sel, i], local[sel, j], s=0.5, c=colour)
        ax.add_patch(plt.Rectangle((-half[i], -half[j]), 2 * half[i], 2 * half[j], fill=False, color="k"))
        ax.set_aspect("equal")
        ax.set_title(name)
    fig.suptitle(box["flags"], fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cmd_find_box(args) -> None:
    config = Path(args.config)
    splats = _ckpt_splats(config)
    c2w = model_frame_cameras(config.parent, Path(args.data))
    means, opac = splats.means.double().numpy(), splats.opacities[:, 0].double().numpy()
    try:
        res = find_box(means, opac, c2w, args.pick)
    except SystemExit:
        # what find_box saw, for a look afterwards: opaque centres near the cameras' look-at point
        centre, half = neighbourhood(c2w)
        keep = (opac > 0) & (np.abs(np.nan_to_num(means) - centre) < 4 * half).all(1)
        idx = np.flatnonzero(keep)[:400_000]
        dump = Path(args.out).with_name("find_box_failure.npz")
        np.savez_compressed(dump, means=means[idx].astype(np.float32), opacity_logits=opac[idx].astype(np.float32),
                            c2w=c2w, look_at=centre)  # fmt: skip
        print(f"find-box failed; its input near the look-at point is in {dump}")
        raise
    Path(args.out).write_text(json.dumps(res, indent=2))
    if args.plot:
        plot_box(means, opac, res, Path(args.plot))
    print(res["flags"])


def cmd_squash_cage(args) -> None:
    """The source cage scaled about the support point under the box centre: ``--up`` along the
    support normal, ``--wide`` across it (a manual edit that keeps the base on the support)."""
    from cagegs_ns.io.atomic import atomic_write_text
    from cagegs_ns.io.mesh import obj_text, read_cage

    box = json.loads(Path(args.box).read_text())
    cage = read_cage(args.cage)
    n = torch.tensor(box["support_plane"]["normal"], dtype=torch.float64)
    c = torch.tensor(box["center"], dtype=torch.float64)
    base = c - (c @ n - box["support_plane"]["offset"]) * n
    v = cage.verts.to(torch.float64) - base
    along = (v @ n)[:, None] * n
    squashed = base + args.up * along + args.wide * (v - along)
    atomic_write_text(Path(args.out), obj_text(squashed, cage.faces, header="source cage squashed"))
    print(f"wrote {args.out}: x{args.up} along the support normal, x{args.wide} across")


def _runs(specs: list[str]) -> list[tuple[str, Path]]:
    return [(s.split("=", 1)[0], Path(s.split("=", 1)[1])) for s in specs]


def cmd_check(args) -> None:
    """Numbers of each deformed run against the source: outside-box Gaussians bitwise equal, the
    support layer's and the object's lowest point's displacement (fractions of the box height)."""
    box_json = json.loads(Path(args.box).read_text())
    box = OrientedBox.from_flags(box_json["center"], box_json["rotation"], box_json["scale"])
    src = _ckpt_splats(Path(args.source))
    n = torch.tensor(box_json["support_plane"]["normal"], dtype=torch.float64)
    off = box_json["support_plane"]["offset"]
    tol = box_json["support_plane"]["tolerance"]
    inside = box.within(src.means)
    h_src = src.means.double() @ n - off
    support = inside & (h_src <= tol)
    obj = inside & (h_src > tol)
    # the box's extent along the support normal (find-box puts its z there; a given box may not)
    height = float((box.size.double() * (box.rotation_matrix.double().T @ n).abs()).sum())
    out = {"box": box.describe(), "in_box": int(inside.sum()), "support": int(support.sum()), "runs": {}}
    for label, cfg in _runs(args.run):
        d = _ckpt_splats(cfg)
        same = all(
            torch.equal(getattr(d, k)[~inside], getattr(src, k)[~inside])
            for k in src.as_dict()
            if k != "opacities"
        ) and torch.equal(d.opacities[~inside], src.opacities[~inside])
        moved = (d.means.double() - src.means.double()).norm(dim=1)
        h_d = d.means.double() @ n - off
        out["runs"][label] = {
            "num_gaussians": d.num,
            "outside_box_bitwise_equal": bool(same),
            "support_max_displacement_over_box_height": float(moved[support].max()) / height
            if bool(support.any())
            else 0.0,
            "object_lowest_before": float(h_src[obj].min()),
            "object_lowest_after": float(h_d[obj].min()),
            "object_lowest_moved_over_box_height": abs(float(h_d[obj].min() - h_src[obj].min())) / height,
            "object_height_before": float(h_src[obj].max()),
            "object_height_after": float(h_d[obj].max()),
        }
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


def _project(cam, pts: np.ndarray) -> np.ndarray:
    """Pixel (x, y) of world points in a nerfstudio camera (OpenGL camera axes)."""
    c2w = cam.camera_to_worlds[0].cpu().numpy().astype(np.float64)
    rot, t = c2w[:3, :3], c2w[:3, 3]
    pc = (pts - t) @ rot
    z = -pc[:, 2]
    fx, fy = float(cam.fx[0, 0]), float(cam.fy[0, 0])
    cx, cy = float(cam.cx[0, 0]), float(cam.cy[0, 0])
    return np.stack([fx * pc[:, 0] / z + cx, -fy * pc[:, 1] / z + cy], 1)


def zoom_window(xy: np.ndarray, width: int, height: int, min_side: int = 48) -> tuple[int, int, int, int]:
    """A square crop (x0, y0, x1, y1) holding the projected points xy, clipped to the image."""
    lo, hi = xy.min(0), xy.max(0)
    side = int(max(min_side, 1.3 * float((hi - lo).max())))
    side = min(side, width, height)
    cx, cy = (lo + hi) / 2
    x0 = int(min(max(0, cx - side / 2), width - side))
    y0 = int(min(max(0, cy - side / 2), height - side))
    return x0, y0, x0 + side, y0 + side


def pick_cameras(cams, centre: np.ndarray, count: int = 3) -> list[int]:
    """Training cameras that see ``centre`` nearest the image centre, spread in azimuth."""
    scores = []
    for i in range(len(cams)):
        cam = cams[i : i + 1]
        xy = _project(cam, centre[None])[0]
        w, h = float(cam.width[0, 0]), float(cam.height[0, 0])
        off = np.hypot(xy[0] / w - 0.5, xy[1] / h - 0.5)
        pos = cam.camera_to_worlds[0, :3, 3].cpu().numpy()
        az = math.atan2(pos[1] - centre[1], pos[0] - centre[0])
        scores.append((off, az, i))
    good = sorted(s for s in scores if s[0] < 0.3) or sorted(scores)
    chosen: list[tuple[float, float, int]] = []
    for s in good:
        if all(abs(math.remainder(s[1] - c[1], 2 * math.pi)) > 2 * math.pi / (count + 2) for c in chosen):
            chosen.append(s)
        if len(chosen) == count:
            break
    return [c[2] for c in chosen] or [good[0][2]]


def cmd_render(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cagegs_ns.ns.config_io import eval_setup_any_run

    box = json.loads(Path(args.box).read_text())
    obb = OrientedBox.from_flags(box["center"], box["rotation"], box["scale"])
    n = np.asarray(box["support_plane"]["normal"])
    c = np.asarray(box["center"])
    base = c - (c @ n - box["support_plane"]["offset"]) * n
    rot = obb.rotation_matrix.numpy()
    half = obb.size.numpy() / 2
    corners = np.array([[sx, sy, 0.0] for sx in (-1, 1) for sy in (-1, 1)]) * half
    contact = base + corners @ rot.T * 0.8  # the footprint on the support
    top = contact + n * box["object_height"]
    region = np.concatenate([contact, top])
    runs = _runs(args.run)
    images: dict[str, list[np.ndarray]] = {}
    cams_used: list[int] = []
    windows = []
    for label, cfg in runs:
        _, pipeline, _, _ = eval_setup_any_run(cfg, test_mode="inference")
        pipeline.model.eval()
        cams = pipeline.datamanager.train_dataset.cameras
        if not cams_used:
            cams_used = pick_cameras(cams, base + 0.5 * box["object_height"] * n)
            for i in cams_used:
                cam = cams[i : i + 1]
                windows.append(
                    zoom_window(_project(cam, region), int(cam.width[0, 0]), int(cam.height[0, 0]))
                )
        out = []
        with torch.no_grad():
            for i in cams_used:
                cam = cams[i : i + 1].to(pipeline.model.device)
                out.append(pipeline.model.get_outputs_for_camera(cam)["rgb"].clamp(0, 1).cpu().numpy())
        images[label] = out
        del pipeline
        torch.cuda.empty_cache()
    labels = [lb for lb, _ in runs]
    for kind in ("full", "zoom"):
        fig, axes = plt.subplots(
            len(cams_used), len(labels), figsize=(3.2 * len(labels), 3.4 * len(cams_used))
        )
        axes = np.atleast_2d(axes).reshape(len(cams_used), len(labels))
        for r, cam_i in enumerate(cams_used):
            x0, y0, x1, y1 = windows[r]
            for col, lb in enumerate(labels):
                img = images[lb][r]
                ax = axes[r, col]
                if kind == "zoom":
                    ax.imshow(img[y0:y1, x0:x1], interpolation="nearest")
                else:
                    ax.imshow(img)
                    ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="yellow", lw=1))
                ax.set_xticks([])
                ax.set_yticks([])
                if r == 0:
                    ax.set_title(lb)
                if col == 0:
                    ax.set_ylabel(f"train camera {cam_i}")
        fig.tight_layout()
        fig.savefig(f"{args.out_prefix}_{kind}.png", dpi=110)
        plt.close(fig)
    print(f"rendered cameras {cams_used} of {labels}")


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("find-box")
    p.add_argument("config")
    p.add_argument("data")
    p.add_argument("out")
    p.add_argument("--pick", choices=["tallest", "round", "elongated", "largest"], default="tallest")
    p.add_argument("--plot", default=None, help="also draw the box over the Gaussians into this PNG")
    p = sub.add_parser("squash-cage")
    p.add_argument("cage")
    p.add_argument("box")
    p.add_argument("out")
    p.add_argument("--up", type=float, default=0.6)
    p.add_argument("--wide", type=float, default=1.25)
    p = sub.add_parser("check")
    p.add_argument("source")
    p.add_argument("box")
    p.add_argument("out")
    p.add_argument("--run", action="append", required=True)
    p = sub.add_parser("render")
    p.add_argument("box")
    p.add_argument("out_prefix")
    p.add_argument("--run", action="append", required=True)
    args = ap.parse_args()
    {"find-box": cmd_find_box, "squash-cage": cmd_squash_cage, "check": cmd_check, "render": cmd_render}[
        args.cmd
    ](args)


if __name__ == "__main__":
    main()
