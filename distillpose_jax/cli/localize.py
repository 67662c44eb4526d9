"""``bin/localize``: absolute camera poses of RGB images against a database.

Without ``--workdir`` (a database from ``bin/build-db`` without a model, or any database with geometry) every image
is localized by PnP on the database's 3-D points alone; where PnP finds fewer than the minimum inliers the image is
reported as not localized (``"localized": false``, ``inliers`` 0, the retrieved frame named), never given a pose
silently. With ``--workdir`` the paper's localizer answers; ``--workdir W1 --db DB1 --workdir W2 --db DB2 ...``
(pairs in order) localizes with the ensemble variant (``inference.localize_ensemble``). Every entry of a model
carries ``confidence`` in [0, 1] (``inference.confidence``). ``--refine pnp`` (one model, a database built with
``bin/build-db --geometry``) adds ``inliers``: the PnP inliers of the pose, 0 where the head's pose was kept.
Each query is solved with its own camera (``--intrinsics``, its ``STEM.intrinsics.json``, or the capture's camera,
undistorting the photo as taken: ``--query-camera``), and an image of another aspect is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.cli.common import (
    check_not_an_input,
    check_output_dir,
    check_output_file,
    check_output_folder,
    command,
    whole_folder,
)
from distillpose_jax.data.cameras import (
    SEVEN_SCENES_COLOR_INTRINSICS,
    CaptureCamera,
    image_intrinsics,
    read_camera_file,
)
from distillpose_jax.data.sevenscenes import DatasetError, is_layout_frame, load_color
from distillpose_jax.inference.confidence import calibration_note
from distillpose_jax.pnp import settings as pnp_settings
from distillpose_jax.pnp.settings import PnPSettings
from distillpose_jax.eval import scene3d
from distillpose_jax.eval.pictures import matches_picture, scene_picture
from distillpose_jax.inference.pose_files import PoseRow, write_colmap, write_tum
from distillpose_jax.pnp import solve
from distillpose_jax.localize_options import FLAG_NAMES, LocalizeOptions, add_variant_flags
from distillpose_jax.inference import (
    Database,
    Localizer,
    LocalizeError,
    load_model,
    localize_ensemble,
)

QUERY_CAMERAS = ("auto", "capture", "undistorted")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="localize", description="Absolute camera poses of RGB images.")
    ap.add_argument("--workdir", action="append", default=[],
                    help="trained workdir (the paper's localizer); repeat with --db for an ensemble (the n-th --db "
                         "belongs to the n-th --workdir); without it: PnP alone on a database with geometry")
    ap.add_argument("--db", required=True, action="append", help="database built with bin/build-db (by the same model)")
    ap.add_argument("--layer", type=int)
    ap.add_argument("--method", default="distillpose", choices=("distillpose", "nnnet"))
    add_variant_flags(ap)  # --head-step, --gate, --top-k, --refine (localize_options; --refine pnp is always on without --workdir)
    ap.add_argument("--intrinsics", metavar="JSON",
                    help="the queries' camera for PnP (fx, fy, cx, cy, width, height, scaled to each image; with "
                         "\"model\": \"OPENCV\" and \"coeffs\": {\"k1\": ...} a distorted photo, undistorted first); "
                         "default: an image's own STEM.intrinsics.json beside it, else --query-camera")
    ap.add_argument("--query-camera", choices=QUERY_CAMERAS, default="auto",
                    help="where the database records the capture's distorted camera: 'capture' undistorts each photo "
                         "as that camera took it, 'undistorted' takes the photos as undistorted already (the import's "
                         "own frames), 'auto' (default) the first for any file not named as an imported frame "
                         "(frame-XXXXXX.color.*)")
    pnp_settings.add_flags(ap)  # --pnp-candidates K, --pnp-min-inliers N, ...: the PnP path's settings
    ap.add_argument("--json", help="write all poses to this JSON file")
    ap.add_argument("--tum", metavar="FILE", help="write the localized poses as a TUM trajectory (timestamp tx ty tz qx "
                                                  "qy qz qw; TUM RGB-D's evaluation tools, evo)")
    ap.add_argument("--colmap", metavar="DIR", help="write the localized poses as a COLMAP text model (cameras.txt, "
                                                    "images.txt, points3D.txt; COLMAP's GUI, pycolmap)")
    ap.add_argument("--pictures", metavar="DIR", help="write per image STEM.matches.png (the query beside the retrieved "
                    "frame, its matches green where the pose explains them) and STEM.scene.png (the database's cameras "
                    "and points with the localized camera, from above)")
    ap.add_argument("--pose-dir", help="write one 7-Scenes-style NAME.pose.txt (4x4 camera-to-world) per localized "
                                       "image here")
    ap.add_argument("images", nargs="+")
    return ap


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    options, given, geometric_only = check_arguments(args)
    dbs = load_databases(args, options, geometric_only)
    results, rows, unlocalized, failed, drawn = localize_images(args, options, given, dbs, geometric_only)
    write_outputs(args, results, rows, unlocalized, drawn, dbs[0])
    if options.refine and geometric_only:
        print(f"localized {len(rows)} of {len(args.images)} images by PnP" +
              (f"; not localized: {len(unlocalized)} (too few inliers: no pose is claimed for them)" if unlocalized else ""))
    if failed:
        raise LocalizeError(f"{failed} of {len(args.images)} images could not be localized (see above); "
                            "the others' poses were written")


def check_arguments(args) -> tuple[LocalizeOptions, object, bool]:
    """(options, the --intrinsics camera or None, PnP alone?) from the flags, each bad combination refused by name
    before anything is loaded; the outputs checked writable and not inputs."""
    for flag, path in (("--json", args.json), ("--tum", args.tum)):
        check_output_file(path, flag)
    check_not_an_input({"--json": args.json, "--tum": args.tum}, [*args.images, *args.db, *args.workdir])
    if args.colmap:
        check_output_folder(Path(args.colmap), "localize --colmap", args.images)
    if args.pictures:
        check_output_folder(Path(args.pictures), "localize --pictures", args.images)
    geometric_only = not args.workdir
    if geometric_only:
        used = [flag for flag, on in (("--layer", args.layer is not None), ("--method", args.method != "distillpose"),
                                      ("--head-step", args.head_step != 1.0), ("--gate", args.gate is not None),
                                      ("--top-k", args.top_k != 1)) if on]
        if used:
            raise LocalizeError(f"{', '.join(used)}: options of the paper's localizer; give --workdir (without it the "
                                "images are localized by PnP alone)")
        if len(args.db) != 1:
            raise LocalizeError(f"{len(args.db)} --db without --workdir: PnP alone localizes against one database")
    pnp = pnp_settings.from_flags(args)
    refine = "pnp" if geometric_only else args.refine
    if pnp != PnPSettings() and not refine:
        raise LocalizeError("--pnp-* settings are the PnP path's: add --refine pnp (or localize without --workdir)")
    options = LocalizeOptions(args.method, args.head_step, args.gate, args.top_k, refine,
                              pnp if pnp != PnPSettings() else None).check(FLAG_NAMES)
    if not geometric_only and len(args.workdir) != len(args.db):
        raise LocalizeError(f"{len(args.workdir)} --workdir but {len(args.db)} --db: give one database per workdir, in the same order")
    if args.intrinsics and not options.refine:
        raise LocalizeError("--intrinsics is the queries' camera for --refine pnp; without --refine it is not used")
    given = read_camera_file(args.intrinsics) if args.intrinsics else None
    if len(args.workdir) > 1 and args.refine:
        raise LocalizeError("--refine localizes with one model and its database, not an ensemble")
    if len(args.workdir) > 1 and args.method != "distillpose":
        raise LocalizeError(f"an ensemble (several --workdir) localizes with --method distillpose, not {args.method}")
    pose_names = {}
    if args.pose_dir:
        check_output_dir(args.pose_dir, "--pose-dir")
        for path in args.images:
            name = pose_file_name(path)
            if name in pose_names and pose_names[name] != path:
                raise LocalizeError(f"{pose_names[name]} and {path} would both write {name} in --pose-dir; "
                                    "localize them in separate runs (or with separate --pose-dir)")
            pose_names[name] = path
    return options, given, geometric_only


def load_databases(args, options: LocalizeOptions, geometric_only: bool) -> list[Database]:
    """The databases (with their models, or one with geometry alone), refused where they cannot serve the flags."""
    if geometric_only:
        dbs = [Database.load(args.db[0])]
        if dbs[0].geometry is None:
            raise LocalizeError(f"{args.db[0]}: has no geometry, so it needs its model: give --workdir, or build the "
                                "database with bin/build-db --geometry (no model needed)")
        if dbs[0].learned:
            print(f"note: {args.db[0]}: localized by PnP on its geometry alone (no --workdir: its model is not used)",
                  file=sys.stderr)
    else:
        layer = args.layer or (4 if args.method == "nnnet" else None)
        dbs = [Database.load(d, load_model(w, layer)) for w, d in zip(args.workdir, args.db)]
        note = calibration_note(len(dbs[0]))
        if note:
            print(note, file=sys.stderr)
    if args.query_camera == "capture" and (dbs[0].geometry is None or dbs[0].geometry.capture is None):
        raise LocalizeError(f"{args.db[0]}: --query-camera capture: the database records no lens (its frames were "
                            "pinhole, or imported before lenses were recorded); give the photos' camera with --intrinsics")
    if args.pictures and (dbs[0].geometry is None or len(dbs) > 1):
        raise LocalizeError(f"{args.db[0]}: --pictures draws PnP's matches: it needs one database with geometry "
                            "(bin/build-db --geometry, or without --workdir)")
    if options.refine:  # the database's own problem, said once, before any image
        if dbs[0].geometry is None:
            raise LocalizeError(f"{args.db[0]}: --refine pnp needs a database built with bin/build-db --geometry")
        if dbs[0].geometry.point_kind == "none":
            raise LocalizeError(f"{args.db[0]}: {dbs[0].geometry.report()}")
    return dbs


def localize_images(args, options: LocalizeOptions, given, dbs: list[Database], geometric_only: bool):
    """(JSON entries, localized PoseRows, not-localized paths, failed count, pictures to draw): each image in turn,
    its line printed as it is solved; a bad image is reported and the others go on. Pose files written here."""
    minimum = None
    if options.refine:
        minimum = (options.pnp or PnPSettings()).for_points(dbs[0].geometry.point_kind).min_inliers
    results, rows, unlocalized, failed, drawn = [], [], [], 0, []
    members = [Localizer(None if geometric_only else db.model, db) for db in dbs]  # set up once for every image
    for path in args.images:
        try:
            img = load_color(path)
            camera, said = None, None
            if options.refine:
                camera, said = query_camera(path, given, args.intrinsics, dbs[0], args.query_camera)
            if len(dbs) == 1:
                p = members[0](img, options, refine_intrinsics=camera)
            else:
                p = localize_ensemble(img, members, head_step=options.head_step, gate=options.gate, top_k=options.top_k)
        except (DatasetError, LocalizeError) as e:  # one bad image never discards the others' poses
            failed += 1
            print(f"error: {path}: {e}", file=sys.stderr)
            results.append({"image": path, "error": str(e)})
            continue
        entry, line = describe(path, p, dbs, said, minimum)
        results.append(entry)
        print(line)
        if args.pictures:
            drawn.append((path, img, camera, p))
        if not entry["localized"]:
            unlocalized.append(path)
            continue
        rows.append(PoseRow(path, p.t, p.q, image_camera(camera, img, dbs[0])))
        if args.pose_dir:
            out = Path(args.pose_dir)
            out.mkdir(parents=True, exist_ok=True)
            atomic.savetxt(out / pose_file_name(path), p.matrix(), fmt="%.18e")
    return results, rows, unlocalized, failed, drawn


def write_outputs(args, results, rows, unlocalized, drawn, db: Database) -> None:
    """--json, --tum, --colmap and --pictures, each written whole (a temporary beside it, renamed into place)."""
    if args.json:
        atomic.write_json(args.json, results, indent=1)
    if args.tum:
        write_tum(args.tum, rows, [f"not localized: {u}" for u in unlocalized])
    if args.colmap:
        with whole_folder(Path(args.colmap), "localize --colmap", args.images) as partial:
            write_colmap(partial, rows)
    if args.pictures:
        interactive = scene3d.available()
        with whole_folder(Path(args.pictures), "localize --pictures", args.images) as partial:
            for path, img, camera, p in drawn:
                draw_pictures(partial, path, img, camera, p, db)
            if interactive:
                scene3d.scene_html(partial / "scene.html", db.t, db.q, db.geometry.points[db.geometry.valid],
                                   [(Path(path).name, p.t, p.q, int(p.index), picture_state(p)) for path, _, _, p in drawn],
                                   db.units, f"{db.scene}: {len(drawn)} photos against {len(db)} database frames")
        print(f"wrote {args.pictures}: {2 * len(drawn)} pictures (STEM.matches.png, STEM.scene.png)" +
              (" and scene.html (interactive 3-D, opens offline)" if interactive else
               "; scene.html (interactive 3-D) needs plotly: pip install 'distillpose-jax[viz]'"))


def query_camera(path: str, given, given_path: str | None, db: Database, mode: str):
    """(camera PnP solves the image with, a few words saying which): ``--intrinsics``, the image's own
    ``STEM.intrinsics.json``, the capture's distorted camera (``--query-camera``) or the database's pinhole one."""
    if given is not None:
        return given, f"--intrinsics {given_path}" + (", undistorted" if isinstance(given, CaptureCamera) else "")
    own = image_intrinsics(path)
    if own is not None:
        return own, "its own intrinsics.json"
    capture = db.geometry.capture if db.geometry is not None else None
    if capture is not None and (mode == "capture" or (mode == "auto" and not is_layout_frame(path))):
        return capture, f"the capture's {capture.model} camera, undistorted"  # its aspect: checked where PnP solves
    cam = db.geometry.intrinsics if db.geometry is not None else None
    return None, (f"the database's pinhole camera (fx={cam.fx:.1f})" if cam else None)


def image_camera(camera, img: np.ndarray, db: Database):
    """The camera of the image on disk, at its size (what the COLMAP model names)."""
    h, w = img.shape[:2]
    cam = camera or (db.geometry.intrinsics if db.geometry is not None else None)
    return (cam or SEVEN_SCENES_COLOR_INTRINSICS).scaled(w, h)


def picture_state(p) -> str:
    """How a picture names a pose: PnP's with its inliers, NOT LOCALIZED, or the head's."""
    return (f"PnP, {int(p.inliers)} inliers" if p.source == "pnp" else "NOT LOCALIZED" if p.source == "retrieved" else
            "the head's pose")


def draw_pictures(folder: Path, path: str, img: np.ndarray, camera, p, db: Database) -> None:
    """``eval.pictures``' two pictures of one localized image, named by its stem."""
    stem = Path(path).name.rsplit(".", 1)[0]
    seen, pinhole = solve.query_view(img, camera or db.geometry.intrinsics)
    i = int(p.index)
    frame = db.frame_path(i)
    state = picture_state(p)
    matches_picture(folder / f"{stem}.matches.png", seen, pinhole, p.t, p.q, db.geometry, i, db.t[i], db.q[i],
                    None if frame is None else load_color(frame), f"{Path(path).name} ({state}) and {db.source_name(i)}")
    scene_picture(folder / f"{stem}.scene.png", db.t, db.q, db.geometry, p.t, p.q, i, db.units,
                  f"{Path(path).name}: {state}; retrieved {db.source_name(i)}")


def describe(path: str, p, dbs: list, camera: str | None, minimum: int | None) -> tuple[dict, str]:
    """(JSON entry, printed line) of one localized image; ``minimum``: the inliers PnP needs."""
    db = dbs[0]
    pose = p.matrix()
    localized = p.source != "retrieved"
    entry = {"image": path, "localized": bool(localized), "t": p.t.tolist(), "q": p.q.tolist(), "pose": pose.tolist(),
             "neighbour": p.name, "neighbour_index": np.asarray(p.index).tolist()}
    if len(dbs) == 1:
        entry["neighbour_source"] = db.source_name(int(p.index))
    if p.distance is not None:
        entry["distance"] = np.asarray(p.distance, float).tolist()
    if p.confidence is not None:
        entry["confidence"] = float(p.confidence)
    if p.inliers is not None:
        entry |= {"source": str(p.source), "inliers": int(p.inliers), "pnp_inliers_found": int(p.found)}
    if camera:
        entry["camera"] = camera
    vec = f"t = {np.array2string(p.t, precision=4)}  q = {np.array2string(p.q, precision=4)}"
    cam = f"; camera: {camera}" if camera else ""
    if p.source == "retrieved":
        line = (f"{path}: NOT LOCALIZED: PnP found {int(p.found)} inliers, fewer than the {minimum} it needs (retrieved "
                f"{db.source_name(int(p.index))}{cam}); no pose is claimed: the JSON holds the retrieved frame's pose, "
                "marked \"localized\": false")
        return entry, line
    if p.confidence is None:  # PnP alone
        where = f"PnP inliers {int(p.inliers)}, retrieved {db.source_name(int(p.index))}{cam}"
    else:
        where = (f"neighbour {db.source_name(int(p.index))}, distance {float(p.distance):.3f}" if len(dbs) == 1 else
                 f"ensemble of {len(dbs)}, neighbours {', '.join(p.name)}") + f", confidence {float(p.confidence):.2f}"
        if p.inliers is not None:
            where += f", PnP inliers {int(p.inliers)}" + ("" if p.source == "pnp" else
                                                          f" (found {int(p.found)}, fewer than {minimum}: the head's "
                                                          "pose)") + cam
    return entry, f"{path}: {vec}  ({where})"


def pose_file_name(image_path: str) -> str:
    """``frame-000001.color.png`` -> ``frame-000001.pose.txt`` (7-Scenes naming)."""
    name = Path(image_path).name
    for ext in (".color.png", ".color.jpg"):
        name = name.replace(ext, "")
    return name.rsplit(".", 1)[0] + ".pose.txt"


cli = command(main)
