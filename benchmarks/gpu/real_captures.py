"""Helpers of ``real_captures.sh``: an image target, the PSNR outside the object's box, contact
sheets and the results JSON.

Usage:
    python benchmarks/gpu/real_captures.py silhouette RUN/config.yml MESH CAMERA OUT.png [--mesh-up y]
    python benchmarks/gpu/real_captures.py psnr SRC_RENDERS DEF_RENDERS RUN/config.yml REPORT.json OUT.json
    python benchmarks/gpu/real_captures.py sheet OUT.jpg --views 8 --row label=RENDERS ...
    python benchmarks/gpu/real_captures.py part OUT.json SOURCE TARGET RC SRC/config.yml RUN_DIR PSNR.json LOG
    python benchmarks/gpu/real_captures.py results OUT.json PART.json ...

``silhouette`` draws the mask of a mesh as training camera CAMERA (nerfstudio's train split) sees it
when the mesh stands in the box that the default selection finds (its bounds scaled onto the
object's core, its up axis turned onto the model's z): a user's photo of the shape they want.

``psnr`` compares two ``ns-render dataset`` outputs (the source run's and a deformed run's) on
the pixels whose camera rays miss the deformed run's selection box (from its deform_report.json):
everything the object does not cover must look as it did. Where the reshaped object reaches out of
that box, those pixels show the object, so ``psnr_outside_object`` also leaves out the pixels whose
rays meet the box around the reshaped object (the deformed run's Gaussians that moved, in the
selection box's axes).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image


def _cameras(config: Path) -> dict[str, object]:
    """The cameras of a run's dataset (model frame) by image file stem."""
    from cagegs_ns.objects import run_cameras

    cams, why = run_cameras(config)
    if cams is None:
        raise SystemExit(f"no cameras for {config}: {why}")
    return {cam.name: cam for cam in cams}


def cmd_silhouette(args) -> None:
    import trimesh

    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.ns.cameras import cameras_from_run
    from cagegs_ns.objects import find_object, run_cameras
    from cagegs_ns.targets import up_rotation

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(args.config))
    cams, _ = run_cameras(args.config)
    found = find_object(splats.means, splats.opacities, cams, up="z")
    core = splats.means[found.core].double().numpy()
    lo, hi = np.quantile(core, 0.01, axis=0), np.quantile(core, 0.99, axis=0)
    mesh = trimesh.load(args.mesh, force="mesh")
    pts = np.asarray(mesh.sample(400_000), dtype=np.float64)
    pts = pts @ up_rotation(args.mesh_up).T  # mesh up -> +y
    pts = pts[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # +y -> +z (a proper rotation)
    mlo, mhi = pts.min(0), pts.max(0)
    scale = float(np.min((hi - lo) / np.maximum(mhi - mlo, 1e-9)))
    pts = (pts - (mlo + mhi) / 2) * scale + (lo + hi) / 2
    pts[:, 2] += lo[2] - pts[:, 2].min()  # stands where the object stands
    cam, _ = cameras_from_run(args.config, [args.camera])[0]
    uv, z = cam.project(torch.from_numpy(pts))
    uv, z = uv.numpy(), z.numpy()
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    mask = np.zeros((cam.height, cam.width), dtype=bool)
    mask[uv[ok, 1].astype(int), uv[ok, 0].astype(int)] = True
    from scipy import ndimage

    r = max(1, round(0.004 * max(cam.width, cam.height)))
    mask = ndimage.binary_closing(ndimage.binary_dilation(mask, iterations=r), iterations=2 * r)
    rgba = np.zeros((cam.height, cam.width, 4), dtype=np.uint8)
    rgba[..., 3] = mask * 255
    Image.fromarray(rgba, "RGBA").save(args.out)
    print(f"wrote {args.out}: {int(mask.sum())} pixels of {mask.size}, camera {args.camera}")


def _box_of_report(report: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(centre, rotation [3, 3], half size) of a deformed run's selection box, or None."""
    from cagegs_ns.select import rpy_to_matrix

    sel = report.get("selection") or {}
    box = sel.get("box")
    if not box:
        return None
    return (np.asarray(box["center"], dtype=np.float64), rpy_to_matrix(*box["rotation_rpy"]),
            np.asarray(box["scale"], dtype=np.float64) / 2)  # fmt: skip


def _reshaped_object_box(
    source_config: Path, report_path: Path, box
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The box, in the selection box's axes, around the reshaped object: the 0.5 %-99.5 % quantiles of
    the deformed run's Gaussians that moved (those that differ from the source's); None without a
    box, without moved Gaussians or when the two runs do not hold the same Gaussians."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    if box is None:
        return None
    _, a, _ = load_splatfacto_checkpoint(find_latest_checkpoint(source_config))
    _, b, _ = load_splatfacto_checkpoint(find_latest_checkpoint(Path(report_path).parent / "config.yml"))
    if a.num != b.num:
        return None
    moved = (a.means != b.means).any(1).numpy()
    if moved.sum() < 10:
        return None
    local = b.means[moved].double().numpy() @ box[1]
    lo, hi = np.quantile(local, 0.005, axis=0), np.quantile(local, 0.995, axis=0)
    return box[1] @ ((lo + hi) / 2), box[1], (hi - lo) / 2


def miss_mask(cam, width: int, height: int, box) -> np.ndarray:
    """[H, W] bool: the pixel's ray (through its centre) misses the box."""
    cam = cam.resized(width, height)
    centre, rot, half = box
    c2w = cam.camera_to_world.numpy()
    j, i = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack([(j - cam.cx) / cam.fx, (i - cam.cy) / cam.fy, np.ones_like(j)], -1)
    d = (d_cam @ c2w[:3, :3].T) @ rot
    o = (c2w[:3, 3] - centre) @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    return ~(tmax >= np.maximum(tmin, 0.0))


def _renders(folder: Path) -> dict[str, Path]:
    return {
        p.stem: p for p in sorted(Path(folder).rglob("*")) if p.suffix.lower() in (".png", ".jpg", ".jpeg")
    }


def cmd_psnr(args) -> None:
    report = json.loads(Path(args.report).read_text())
    box = _box_of_report(report)
    reshaped = _reshaped_object_box(Path(args.config), Path(args.report), box)
    src, dst = _renders(args.source), _renders(args.deformed)
    cams = _cameras(Path(args.config))
    sq, count, views = 0.0, 0, []
    sq_obj, count_obj = 0.0, 0  # pixels that miss the selection box and the reshaped object's box
    for stem, path in src.items():
        if stem not in dst or stem not in cams:
            continue
        a = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255
        b = np.asarray(Image.open(dst[stem]).convert("RGB"), dtype=np.float64) / 255
        mask = (
            np.ones(a.shape[:2], dtype=bool)
            if box is None
            else miss_mask(cams[stem], a.shape[1], a.shape[0], box)
        )
        err = ((a - b) ** 2)[mask]
        if reshaped is not None:
            both = mask & miss_mask(cams[stem], a.shape[1], a.shape[0], reshaped)
            e2 = ((a - b) ** 2)[both]
            sq_obj += float(e2.sum())
            count_obj += int(e2.size)
        sq += float(err.sum())
        count += int(err.size)
        mse = float(err.mean()) if err.size else float("nan")
        views.append({"view": stem, "pixels_outside_box": int(mask.sum()), "psnr": _psnr(mse)})
    mse = sq / count if count else float("nan")
    out = {"psnr_outside_box": _psnr(mse), "views": len(views), "pixels": count // 3, "per_view": views,
           "worst_view_psnr": min((v["psnr"] for v in views), default=float("nan")), "box": report.get("selection", {}).get("box")}  # fmt: skip
    if reshaped is not None:
        out["psnr_outside_object"] = _psnr(sq_obj / count_obj if count_obj else float("nan"))
        out["object_box_from"] = "moved Gaussians"
        out["pixels_outside_object"] = count_obj // 3
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"PSNR outside the box {out['psnr_outside_box']:.2f} dB over {len(views)} views")
    if reshaped is not None:
        print(f"PSNR outside the box and the reshaped object's box {out['psnr_outside_object']:.2f} dB")


def _psnr(mse: float) -> float:
    return float("inf") if mse == 0 else (-10.0 * math.log10(mse) if mse == mse else float("nan"))


def cmd_sheet(args) -> None:
    rows = [(s.split("=", 1)[0], _renders(Path(s.split("=", 1)[1]))) for s in args.row]
    stems = sorted(rows[0][1])
    pick = [
        stems[round(k * (len(stems) - 1) / max(args.views - 1, 1))]
        for k in range(min(args.views, len(stems)))
    ]
    tiles = []
    for label, renders in rows:
        imgs = [Image.open(renders[s]).convert("RGB") if s in renders else None for s in pick]
        if all(im is None for im in imgs):
            print(f"{label}: none of the picked views was rendered; row left out")
            continue
        w, h = next(im.size for im in imgs if im is not None)
        th = args.height
        tw = round(w * th / h)
        row = Image.new("RGB", (tw * len(pick) + 160, th), "white")
        from PIL import ImageDraw

        ImageDraw.Draw(row).text((6, th // 2 - 6), label, fill="black")
        for k, im in enumerate(imgs):
            if im is not None:
                row.paste(im.resize((tw, th)), (160 + k * tw, 0))
        tiles.append(row)
    sheet = Image.new("RGB", (max(t.width for t in tiles), sum(t.height for t in tiles)), "white")
    y = 0
    for t in tiles:
        sheet.paste(t, (0, y))
        y += t.height
    sheet.save(args.out, quality=88)
    print(f"wrote {args.out}")


def cmd_part(args) -> None:
    """One deformation's numbers: the selection, the cage, the guard, the outside of the box against
    the source (bitwise) and the PSNR outside the box."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.select import OrientedBox

    out = {"source": args.source, "target": args.target, "exit_code": int(args.rc)}
    log = Path(args.log).read_text(errors="replace").splitlines() if Path(args.log).is_file() else []
    errors = [line for line in log if line.startswith("error:")]
    if errors:
        out["error"] = errors[-1][len("error:") :].strip()
    report_path = Path(args.run) / "deform_report.json" if args.run else None
    if report_path is not None and report_path.is_file():
        rep = json.loads(report_path.read_text())
        sel, obj = rep.get("selection", {}), rep.get("object", {})
        learning = rep.get("learning") or {}
        image = (rep.get("image_target") or {}).get("fit") or {}
        out.update(
            num_gaussians=rep.get("num_gaussians"), found_by=obj.get("method"), core=obj.get("core"),
            box=obj.get("box_flags"), object=sel.get("object"), support=sel.get("support"),
            outside_box=sel.get("untouched_outside_box"), support_plane=sel.get("support_plane") is not None,
            chamfer_before=learning.get("chamfer_before"), chamfer_after=learning.get("chamfer_after"),
            iou_before=image.get("mean_iou_before"), iou_after=image.get("mean_iou_after"),
            guard=rep.get("guard"), warnings=len(rep.get("warnings", [])), seconds=sum(rep.get("timings", {}).values()),
        )  # fmt: skip
        box = sel.get("box")
        if box:
            _, a, _ = load_splatfacto_checkpoint(find_latest_checkpoint(args.source_config))
            _, b, _ = load_splatfacto_checkpoint(find_latest_checkpoint(Path(args.run) / "config.yml"))
            if b.num != a.num or b.sh_degree != a.sh_degree:
                out["outside_box_changed"] = f"not comparable ({b.num} Gaussians against {a.num})"
            else:
                obb = OrientedBox.from_flags(box["center"], box["rotation_rpy"], box["scale"])
                outside = ~obb.within(a.means)
                same = torch.ones(a.num, dtype=torch.bool)
                for name, t in a.as_dict().items():
                    same &= (getattr(b, name).reshape(a.num, -1) == t.reshape(a.num, -1)).all(1)
                out["outside_box_changed"] = int((outside & ~same).sum())
    if args.psnr and Path(args.psnr).is_file():
        p = json.loads(Path(args.psnr).read_text())
        out.update(
            psnr_outside_box=p["psnr_outside_box"],
            worst_view_psnr=p["worst_view_psnr"],
            views=p["views"],
            psnr_outside_object=p.get("psnr_outside_object"),
            object_box_from=p.get("object_box_from", "deformed cage"),
        )
    rc_file = Path(args.export_rc) if args.export_rc else None
    if rc_file is not None and rc_file.is_file():
        out["export_exit_code"] = int(rc_file.read_text().strip() or -1)
        plys = sorted(Path(args.export).glob("*.ply")) if args.export else []
        if plys:
            from cagegs_ns.io.ply import read_gaussian_ply

            out["export_num_gaussians"] = read_gaussian_ply(plys[0]).num
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(json.dumps({k: v for k, v in out.items() if k != "guard"}))


def cmd_results(args) -> None:
    import platform

    parts, machine = [], None
    for p in args.parts:  # a part of one run, or the results of an earlier call (their runs)
        if Path(p).is_file():
            loaded = json.loads(Path(p).read_text())
            parts.extend(loaded["runs"] if "runs" in loaded else [loaded])
            machine = machine or loaded.get("machine")
    if machine is None:
        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else platform.processor() or "cpu"
        machine = {"gpu": gpu, "torch": torch.__version__}
    out = {"benchmark": "real_captures", "machine": machine,
           "train_iterations": args.iterations, "runs": parts}  # fmt: skip
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}: {len(parts)} runs")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("silhouette")
    s.add_argument("config")
    s.add_argument("mesh")
    s.add_argument("camera", type=int)
    s.add_argument("out")
    s.add_argument("--mesh-up", default="y")
    p = sub.add_parser("psnr")
    for name in ("source", "deformed", "config", "report", "out"):
        p.add_argument(name)
    h = sub.add_parser("sheet")
    h.add_argument("out")
    h.add_argument("--row", action="append", required=True)
    h.add_argument("--views", type=int, default=8)
    h.add_argument("--height", type=int, default=160)
    q = sub.add_parser("part")
    for name in ("out", "source", "target", "rc", "source_config", "run", "psnr", "log"):
        q.add_argument(name)
    q.add_argument("--export", default="", help="the folder ns-export gaussian-splat wrote into")
    q.add_argument("--export-rc", default="", help="a file holding ns-export's exit code")
    r = sub.add_parser("results")
    r.add_argument("out")
    r.add_argument("--iterations", type=int, default=3000)
    r.add_argument("parts", nargs="+")
    args = ap.parse_args()
    commands = {"silhouette": cmd_silhouette, "psnr": cmd_psnr, "sheet": cmd_sheet, "part": cmd_part,
                "results": cmd_results}  # fmt: skip
    commands[args.cmd](args)


if __name__ == "__main__":
    main()
