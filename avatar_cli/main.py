"""The ``avatar`` command: parses arguments, calls package functions, prints results.

No logic lives here. Bad input (a ValueError or OSError from the packages) becomes one
line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))


def _library(args, create: bool = False):
    from avatars.library import Library, default_root

    return Library.open(Path(args.library) if args.library else default_root(), create=create)


# ------------------------------------------------------------------ commands


def _import_summary(done: dict) -> str:
    """How a third-party file's parts were put together, in words ("" if nothing was)."""
    def count(n, one, many):
        return f"{n} {one if n == 1 else many}"

    parts = []
    if done.get("meshes_merged"):
        parts.append(f"merged {count(done['meshes_merged'], 'skinned mesh', 'skinned meshes')}")
    if done.get("meshes_attached"):
        parts.append(f"attached {count(done['meshes_attached'], 'mesh', 'meshes')} to joints")
    if done.get("materials_combined"):
        parts.append(f"combined {count(done['materials_combined'], 'material', 'materials')} in one texture")
    return ", ".join(parts)


def cmd_inspect(args) -> int:
    from avatars.inspect import describe

    info = describe(args.file)
    notes = info.pop("warnings", [])
    if args.json:
        _print_json(info)
    else:
        print(f"{args.file}: {info['vertices']} vertices, {info['faces']} faces, "
              f"{len(info['joints'])} joints, up to {info['max_influences']} influences per vertex")
        print("joints: " + ", ".join(info["joints"]))
        tex = info["texture"]
        cutoff = info["alpha_cutoff"]
        print("colour: " + (f"a {tex[0]}x{tex[1]} texture" if tex else "vertex colours" if info["colors"]
                            else "a flat base colour")
              + (f"; cut out below alpha {cutoff:g}" if cutoff is not None else "")
              + ("; double-sided" if info["double_sided"] else ""))
        maps = ", ".join(f"{name.replace('_', '-')} {w}x{h}" for name, (w, h) in info["maps"].items())
        print(f"material: metallic {info['metallic']:g}, roughness {info['roughness']:g}"
              + (f"; maps: {maps}" if maps else ""))
        put_together = _import_summary(info["import"])
        if put_together:
            print(f"import: {put_together}")
        vrm = info.get("vrm")
        if vrm:
            thumb = vrm["thumbnail"]
            print(f"VRM {vrm['version']}: {vrm['name']!r} by {', '.join(vrm['authors']) or 'no one named'}, "
                  f"{vrm['human_bones']} human bones, "
                  + (f"a {thumb[0]}x{thumb[1]} thumbnail" if thumb else "no thumbnail"))
        for a in info["animations"]:
            print(f"animation {a['name']!r}: {a['duration']:.3f} s")
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    return 0


def cmd_validate(args) -> int:
    from avatars import validation

    reports = validation.validate(*args.files)
    if args.json:
        _print_json([r.__dict__ for r in reports])
    else:
        for r in reports:
            print(r.summary())
    return 0 if all(r.errors == 0 for r in reports) else 1


def _capture_row(c) -> dict:
    m = c.measurements or {}
    return {"id": c.id, "captured_at": c.captured_at.isoformat(), "error": c.error,
            "height_m": m.get("height_m"), "vertices": m.get("vertex_count")}


def cmd_library_list(args) -> int:
    lib = _library(args)
    rows = []
    for s in lib.subjects():
        caps = lib.captures(s.id)
        rows.append({"id": s.id, "display_name": s.display_name, "captures": len(caps),
                     "damaged": sum(c.error is not None for c in caps),
                     "latest": caps[-1].id if caps else None, "error": s.error})
    if args.json:
        _print_json({"library": str(lib.root), "subjects": rows})
        return 0
    print(f"library {lib.root}: {len(rows)} subjects")
    for r in rows:
        extra = f", {r['damaged']} damaged" if r["damaged"] else ""
        err = f"  [{r['error']}]" if r["error"] else ""
        print(f"  {r['id']:<24} {r['captures']:>3} captures{extra}, latest {r['latest']}{err}")
    return 0


def cmd_library_show(args) -> int:
    lib = _library(args)
    s = lib.subject(args.subject)
    caps = [_capture_row(c) for c in lib.captures(args.subject)]
    if args.json:
        _print_json({"id": s.id, "display_name": s.display_name, "created": s.created,
                     "notes": s.notes, "error": s.error, "captures": caps})
        return 0
    print(f"{s.id} ({s.display_name}), created {s.created}")
    for c in caps:
        if c["error"]:
            print(f"  {c['id']}  DAMAGED: {c['error']}")
        else:
            print(f"  {c['id']}  height {c['height_m']:.3f} m, {c['vertices']} vertices")
    return 0


def cmd_library_timeline(args) -> int:
    from avatars.timeline import format_table, timeline_report, write_csv, write_html, write_plot

    report = timeline_report(_library(args), args.subject)
    if args.json and args.trends:
        from avatars.trend import report_trends

        _print_json({"captures": report.to_json(),
                     "trends": [t.to_json() for t in report_trends(report).values()]})
    elif args.json:
        _print_json(report.to_json())
    else:
        print(format_table(report))
    out = sys.stderr if args.json else sys.stdout
    if args.plot:
        print(f"wrote plot {write_plot(report, args.plot)}", file=out)
    if args.html:
        changes = _change_pictures(_library(args), report, args.proportions) if args.changes else None
        print(f"wrote page {write_html(report, args.html, changes=changes)}", file=out)
    if args.csv:
        print(f"wrote table {write_csv(report, args.csv)}", file=out)
    return 0


def _change_pictures(lib, report, proportions: bool = False) -> dict:
    """{(earlier, later capture id): PNG bytes} of each readable capture against the one
    before (``library timeline --html --changes``)."""
    import io

    from PIL import Image

    from avatars.compare import CompareError, compare_shapes
    from runtime.preview import render_comparison

    rows = [r for r in report.rows if not r.error]
    out = {}
    for before, after in zip(rows, rows[1:]):
        try:
            result = compare_shapes(lib.load((report.subject_id, before.capture)),
                                    lib.load((report.subject_id, after.capture)), proportions=proportions)
        except CompareError as exc:
            print(f"{after.capture} against {before.capture}: not compared ({exc})", file=sys.stderr)
            continue
        buf = io.BytesIO()
        Image.fromarray(render_comparison(result, size=(320, 400))).save(buf, format="PNG")
        out[(before.capture, after.capture)] = buf.getvalue()
    return out


def cmd_library_compare(args) -> int:
    from avatars.compare import compare_shapes

    lib = _library(args)
    captures = lib.captures(args.subject)
    if args.before is None and args.after is None and len(captures) < 2:
        raise ValueError(f"subject {args.subject!r} has {len(captures)} capture(s): comparing needs two")
    after = lib.capture(args.subject, args.after) if args.after else captures[-1]
    if args.before:
        before = lib.capture(args.subject, args.before)
    else:
        at = [c.id for c in captures].index(after.id)
        if at == 0:
            raise ValueError(f"{args.subject}/{after.id} is the first capture: give --before")
        before = captures[at - 1]
    result = compare_shapes(lib.load(before), lib.load(after), proportions=args.proportions)
    if args.json:
        _print_json({"subject": args.subject, "before": before.id, "after": after.id} | result.to_json())
    else:
        scaled = " with the later bone lengths" if args.proportions else ""
        print(f"{args.subject}: {after.id} against {before.id}{scaled} (rigid fit on head, forearms, shins: "
              f"{result.fit_rms_mm:.2f} mm rms); + where the later capture lies outside the earlier")
        print(f"  {'region':<22} {'area':>6} {'mean':>9} {'5 %':>9} {'95 %':>9}")
        for name, r in result.regions.items():
            print(f"  {name:<22} {100 * r['area_share']:5.1f}% {r['mean_mm']:+7.1f} mm "
                  f"{r['p05_mm']:+7.1f} mm {r['p95_mm']:+7.1f} mm")
        h0, h1 = result.height_mm
        print(f"  height {h0:.0f} -> {h1:.0f} mm ({h1 - h0:+.0f} mm); bone lengths (to the next joint):")
        for name, b in result.bones.items():
            print(f"    {name:<16} {b['before_mm']:6.0f} -> {b['after_mm']:6.0f} mm "
                  f"({b['change_mm']:+5.0f} mm, {b['change_pct']:+5.1f} %)")
    if args.png:
        from PIL import Image

        from runtime.preview import render_comparison

        Image.fromarray(render_comparison(result, limit=args.limit / 1000.0)).save(args.png)
        print(f"wrote {args.png} (red: more, blue: less, saturated at {args.limit:g} mm)",
              file=sys.stderr if args.json else sys.stdout)
    return 0


def cmd_library_add(args) -> int:
    from avatars.importing import import_gltf

    lib = _library(args, create=True)
    capture, notes = import_gltf(lib, args.file, args.subject, args.date,
                                 display_name=args.name)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    print(f"added {args.file} as {capture.subject_id}/{capture.id} in {lib.root}")
    return 0


def cmd_library_compress(args) -> int:
    lib = _library(args, create=True)
    lib.set_compression(None if args.how == "none" else args.how)
    said = "compressed with meshopt (lossless)" if args.how == "meshopt" else "plain glTF"
    print(f"captures added to {lib.root} from now on: {said}; earlier ones keep theirs")
    return 0


def cmd_library_verify(args) -> int:
    lib = _library(args)

    def say(item) -> None:
        if not args.json:
            where = f"{item.subject_id}/{item.capture_id}" if item.capture_id else item.subject_id
            print(f"  {where:<44} " + (f"DAMAGED: {item.problem}" if item.problem
                                       else f"ok ({item.files} files, {item.bytes / 1e6:.1f} MB)"))

    items = lib.check(args.subjects or None, parse=args.parse, progress=say)
    bad = [i for i in items if i.problem]
    leftovers = lib.unfinished_writes()
    if args.json:
        _print_json({"library": str(lib.root), "checked": [i.to_json() for i in items],
                     "damaged": len(bad), "unfinished_writes": leftovers})
    else:
        captures = sum(i.capture_id is not None for i in items)
        how = "sha256 and glTF" if args.parse else "sha256"
        print(f"library {lib.root}: {captures} captures checked ({how}), "
              + (f"{len(bad)} damaged" if bad else "all sound")
              + (f"; {leftovers} unfinished writes in .tmp (the next writer removes them)"
                 if leftovers else ""))
    return 1 if bad else 0


def cmd_library_import(args) -> int:
    from avatars.library import Library

    source = Library.open(Path(args.source))
    lib = _library(args, create=True)

    def say(item) -> None:
        if args.json:
            return
        where = f"{item.subject_id}/{item.source_id}"
        said = {"copied": "copied", "identical": "already here",
                "renamed": f"copied as {item.capture_id} (its id was taken by another capture)",
                "damaged": f"NOT COPIED, damaged: {item.problem}",
                "refused": f"NOT COPIED: {item.problem}"}[item.status]
        print(f"  {where:<44} {said}")

    items = lib.import_from(source, args.subjects or None, progress=say)
    counts = {k: sum(i.status == k for i in items) for k in ("copied", "renamed", "identical", "damaged",
                                                             "refused")}
    if args.json:
        _print_json({"library": str(lib.root), "source": str(source.root),
                     "captures": [i.to_json() for i in items], **counts})
    else:
        print(f"imported into {lib.root} from {source.root}: {counts['copied'] + counts['renamed']} "
              f"captures copied ({counts['renamed']} under a new id), {counts['identical']} already "
              f"there, {counts['damaged'] + counts['refused']} not copied")
    return 1 if counts["damaged"] or counts["refused"] else 0


def cmd_library_remove(args) -> int:
    lib = _library(args)
    subject = lib.subject(args.subject)
    if args.capture:
        targets = [lib.capture(args.subject, c) for c in dict.fromkeys(args.capture)]
        what = (f"{len(targets)} capture{'s' if len(targets) > 1 else ''} of {subject.id}: "
                + ", ".join(c.id for c in targets))
    else:
        count = len(lib.captures(args.subject))
        theirs = {0: "it has no captures", 1: "its one capture"}.get(count, f"all {count} of its captures")
        what = f"subject {subject.id} ({subject.display_name})" + (
            f" and {theirs}" if count else f" ({theirs})")
    if not args.yes:
        if not sys.stdin.isatty():
            raise ValueError(f"would remove {what}; nothing removed: add --yes to remove")
        if input(f"remove {what} from {lib.root}? [y/N] ").strip().lower() not in ("y", "yes"):
            print("nothing removed")
            return 1
    if args.capture:
        for c in targets:
            lib.remove_capture(args.subject, c.id)
    else:
        lib.remove_subject(args.subject)
    print(f"removed {what} from {lib.root}")
    return 0


def cmd_library_edit(args) -> int:
    if args.name is None and args.notes is None:
        raise ValueError("library edit: give --name and/or --notes")
    s = _library(args).update_subject(args.subject, display_name=args.name, notes=args.notes)
    if args.json:
        _print_json({"id": s.id, "display_name": s.display_name, "notes": s.notes})
    else:
        print(f"{s.id}: display name {s.display_name!r}" + (f", notes {s.notes!r}" if s.notes else ""))
    return 0


def _compression(args) -> str | None:
    """``--compress`` (None unless asked); refused for a .vrm before any work is done."""
    compress = getattr(args, "compress", None)
    if compress is not None and _is_vrm(args.out):
        raise ValueError("--compress: VRM applications do not read compressed geometry; write a .glb")
    return compress


def cmd_library_export(args) -> int:
    from avatars import gltf

    compress = _compression(args)
    lib = _library(args)
    capture = lib.capture(args.subject, args.capture) if args.capture else lib.latest(args.subject)
    avatar, clips = lib.load_animated(capture)
    if _is_vrm(args.out):
        out = _write_vrm(args.out, avatar, lib.subject(args.subject).display_name, args.author, args.texture,
                         args.faces, args.vrm_version)
        print(f"wrote {out} from {capture.subject_id}/{capture.id}")
        return 0
    out = gltf.write(args.out, _for_glb(avatar, args.texture, args.faces), clips, compress=compress)
    names = f" with {len(clips)} animations ({', '.join(c.name for c in clips)})" if clips else ""
    print(f"wrote {out} from {capture.subject_id}/{capture.id}{names}")
    return 0


def _is_vrm(path) -> bool:
    return Path(path).suffix.lower() == ".vrm"


def _bake_settings(size):
    """``--texture SIZE``: the bake to do (None for 0)."""
    from avatars.texture import BakeSettings

    return None if size == 0 else BakeSettings() if size is None else BakeSettings(size=size)


def _for_glb(avatar, size, faces=None):
    """The avatar to write as a GLB: simplified when ``--faces`` asks, its vertex
    colours baked when ``--texture`` asks (from the full mesh's colours)."""
    full = avatar
    if faces:
        from avatars.simplify import simplify_avatar

        avatar, simplified = simplify_avatar(avatar, faces)
        _say_simplified(simplified)
    if not size:
        return avatar
    from avatars.texture import bake_avatar

    avatar, bake = bake_avatar(avatar, _bake_settings(size), source=None if avatar is full else full)
    _say_baked(bake)
    return avatar


def _write_vrm(path, avatar, name: str, authors, texture=None, faces=None, version="1.0") -> Path:
    """Write a VRM file (re-posed into the VRM T-pose, simplified to ``--faces`` or
    :data:`VRM_FACES` triangles unless ``--faces 0``, vertex colours baked into a texture
    unless ``--texture 0``, a portrait as its thumbnail) and say what was done."""
    from avatars.vrm import VrmMeta, write_vrm

    faces = VRM_FACES if faces is None else faces or None
    out, report = write_vrm(path, avatar, VrmMeta(name=name, authors=tuple(authors or ("rapid-avatar",))),
                            texture=_bake_settings(texture), faces=faces, version=version,
                            thumbnail=_thumbnail(avatar))
    pose = report.tpose
    turns = ", ".join(f"{k} {v:.0f}" for k, v in pose.turns_deg.items() if "UpperArm" in k or "Foot" in k)
    print(f"VRM T-pose: turned {turns} degrees; volume {pose.volume_change * 100:+.1f} %",
          file=sys.stderr)
    if report.simplify is not None:
        _say_simplified(report.simplify)
    if report.texture is not None:
        _say_baked(report.texture)
    return out


def _thumbnail(avatar):
    """A 512 x 512 portrait for the VRM's thumbnail, or None (said) without OpenGL."""
    from runtime.gl import RenderError
    from runtime.preview import render_portrait

    try:
        return render_portrait(avatar, 512)
    except RenderError as exc:
        print(f"VRM thumbnail: left out ({exc})", file=sys.stderr)
        return None


def _say_simplified(report) -> None:
    if report.faces_after == report.faces_before:
        print(f"simplify: the mesh has {report.faces_before} triangles already", file=sys.stderr)
        return
    print(f"simplify: {report.faces_before} -> {report.faces_after} triangles "
          f"({report.error_p99_m * 1000:.1f} mm from the full surface at the 99th percentile) "
          f"in {report.seconds:.1f} s", file=sys.stderr)


def _say_baked(bake) -> None:
    w, h = bake.size
    print(f"texture: the vertex colours baked into a {w}x{h} texture ({bake.charts} charts, "
          f"{bake.vertices_after / bake.vertices_before:.2f}x the vertices at the seams) in "
          f"{bake.atlas_s + bake.raster_s:.1f} s", file=sys.stderr)


def _motion_store(args):
    return _motion_store_at(args.motions)


def _motion_store_at(folder):
    """The imported motions' folder: ``folder``, else ``$AVATAR_MOTIONS``, else ./avatar-motions."""
    import os

    from motions.store import MotionStore

    return MotionStore(Path(folder or os.environ.get("AVATAR_MOTIONS") or "avatar-motions"))


def cmd_motions_list(args) -> int:
    from motions.defaults import CLIP_NAMES

    store = _motion_store(args)
    rows = [{"name": n, "source": "default"} for n in CLIP_NAMES]
    for n in store.names():
        clip = store.load(n)
        rows.append({"name": n, "source": str(store.path(n)), "title": clip.name,
                     "frames": clip.frame_count, "fps": clip.fps, "duration": clip.duration,
                     "joints": clip.skeleton.joint_count})
    if args.json:
        _print_json(rows)
        return 0
    for r in rows:
        if r["source"] == "default":
            print(f"{r['name']:<20} default motion set (real DeepMimic mocap; idle synthetic)")
        else:
            print(f"{r['name']:<20} {r['duration']:7.2f} s  {r['frames']:>5} frames at "
                  f"{r['fps']:g} fps, {r['joints']} joints  ({r['title']})")
    return 0


def cmd_motions_import(args) -> int:
    from avatars.animation import load_motion
    from motions.editing import ClipEdit, edit_clip, parse_trim

    edit = ClipEdit(trim=parse_trim(args.trim) if args.trim else None, mirror=args.mirror,
                    loop=args.loop, loop_search=args.loop_search, in_place=args.in_place)
    store = _motion_store(args)
    clips = load_motion(args.file, scale=args.scale, up=args.up, fps=args.fps, store=store)
    names = _import_names(args.name, store, len(clips), args.force)
    edited = [edit_clip(clip, edit) for clip in clips]      # every edit checked before any save
    for name, (clip, report) in zip(names, edited):
        path = store.save(name, clip, overwrite=args.force)
        print(f"imported {args.file} as {name!r}: {clip.frame_count} frames at {clip.fps:g} fps, "
              f"{clip.duration:.2f} s, {clip.skeleton.joint_count} joints -> {path}")
        if edit.changes_anything:
            print(f"  {report.summary()}")
    return 0


def _import_names(name: str, store, count: int, force: bool) -> list[str]:
    """The names ``count`` imported clips are stored under; refused before anything is
    written when one is taken (without ``force``)."""
    from motions.store import MotionStoreError

    names = [name] if count == 1 else [f"{name}-{i}" for i in range(count)]
    taken = [n for n in names if n in store]
    if taken and not force:
        raise MotionStoreError(f"motion {taken[0]!r} already exists in {store.root} (--force replaces it)")
    return names


def _one_clip(source, store, what: str, **bvh):
    """The one clip of ``source`` (a stored or default clip's name, or a motion file)."""
    from avatars.animation import load_one_motion

    return load_one_motion(source, what, store=store, **bvh)


def cmd_motions_export(args) -> int:
    from avatars.animation import export_motion

    out, clip = export_motion(args.source, args.out, onto=args.onto, ik=not args.no_ik, units=args.units,
                              scale=args.scale, up=args.up, fps=args.fps, store=_motion_store(args))
    if out.suffix.lower() == ".vrma":
        print(f"wrote {out}: {clip.name!r} as VRM Animation ({clip.duration:.2f} s), for any VRM avatar")
    else:
        on = f"{Path(args.onto).name}'s skeleton" if args.onto else "the canonical humanoid"
        print(f"wrote {out}: {clip.name!r} as BVH on {on} ({clip.skeleton.joint_count} joints, "
              f"{clip.frame_count} frames at {clip.fps:g} fps, {args.units})")
    return 0


def cmd_motions_retarget(args) -> int:
    from avatars.animation import retarget_file

    result = retarget_file(args.source, args.onto, args.out, scale=args.scale, up=args.up,
                           fps=args.fps, ik=not args.no_ik, store=_motion_store(args),
                           source_map=args.source_map, target_map=args.target_map,
                           report=args.report, arm_space=not args.no_arm_space)
    for k, (clip, rep) in enumerate(zip(result.clips, result.reports)):
        before = "/".join(f"{x:.1f}" for x in rep.sliding_before_mm)
        after = "/".join(f"{x:.1f}" for x in rep.sliding_after_mm)
        arms = ""
        if result.arm_space is not None:
            a = result.arm_space[k]
            arms = (f"; arms in the torso (left/right) {a.before_mm[0]:.0f}/{a.before_mm[1]:.0f} mm deep, "
                    f"{a.after_mm[0]:.0f}/{a.after_mm[1]:.0f} after raising them up to "
                    f"{a.added_deg[0]:.1f}/{a.added_deg[1]:.1f} deg")
        print(f"{clip.name}: {clip.frame_count} frames; foot sliding (left/right) {before} mm "
              f"per frame before IK, {after} after; bone direction error "
              f"{rep.direction_error_mean_deg:.2f} deg mean{arms}")
    if result.arm_space_note:
        print(f"note: {result.arm_space_note}", file=sys.stderr)
    print(f"wrote {args.out} in {result.seconds:.2f} s" +
          (f"; report {args.report}" if args.report else ""))
    return 0


def cmd_capture(args) -> int:
    from capture.session import SessionSettings, capture_session, open_device, simulated_session

    if args.build and not args.subject:
        raise ValueError("--build needs --subject ID (the library subject the capture is added to)")
    settings = SessionSettings(frames_per_pose=args.frames_per_pose)
    if args.simulate:
        result = simulated_session(args.simulate, args.session, seed=args.seed,
                                   reduced=args.reduced, session_settings=settings, recorded_at=args.date)
    else:
        sensor = open_device(args.device)
        try:
            result = capture_session(sensor, args.session, settings, recorded_at=args.date)
        finally:
            close = getattr(sensor, "close", None)
            if close is not None:
                close()
    done = ", ".join(f"{p} ({result.frames.get(p, 0)} frames)" for p in result.poses)
    print(f"session {result.root}: {done}" +
          (f"; resumed, kept {', '.join(result.skipped)}" if result.skipped else ""))
    if args.build:
        args.source, args.batch = args.session, None
        return cmd_build(args)
    return 0


def _build_settings(args):
    from dataclasses import replace

    from capture.build import BuildSettings

    base = BuildSettings.fast(progress=True) if args.fast else BuildSettings()
    frame = {k: getattr(args, k) for k in ("up", "front", "units") if hasattr(args, k)}  # build only
    rig = replace(base.rig, **frame, weights=replace(base.rig.weights, method=args.weights))
    return replace(base, rig=rig, keep_scans=args.keep_scans, motions=not args.no_motions)


def _preview(args):
    if args.no_preview:
        return None
    from runtime.preview import render_preview

    return render_preview


def _stage_line(stage: str, message: str) -> None:
    if message:  # a stage finished (long stages print their own progress meanwhile)
        print(f"  {stage:<12} {message}", file=sys.stderr, flush=True)


def cmd_build(args) -> int:
    import time

    from capture.build import build

    settings = _build_settings(args)
    library = Path(args.library) if args.library else _default_library()
    if args.batch:
        return _build_batch(args, settings, library)
    if not args.source or not args.subject:
        raise ValueError("build needs SESSION_DIR (or a mesh file) and --subject ID, or --batch 'GLOB'")
    t0 = time.perf_counter()
    result = build(args.source, args.subject, library, captured_at=args.date, settings=settings,
                   preview=_preview(args), progress=_stage_line, display_name=args.name)
    if args.report:
        Path(args.report).write_text(json.dumps(result.to_json(), indent=2, default=str) + "\n")
    height = result.measurements.get("height_m", float("nan"))
    print(f"built {result.subject} capture {result.capture_id} into {result.library}: height "
          f"{height:.3f} m, rig confidence {result.quality['rig']['confidence']:.2f}; "
          f"total {time.perf_counter() - t0:.1f} s")
    return 0


def _default_library():
    from avatars.library import default_root

    return default_root()


def _build_batch(args, settings, library) -> int:
    import time

    from capture.batch import jobs_from_glob, print_outcome, run_batch

    if args.source:
        raise ValueError("--batch takes the sessions from its GLOB; give no SESSION_DIR")
    if not args.subject_from_dir and not args.subject:
        raise ValueError("--batch needs --subject-from-dir (or one --subject ID for every session)")
    jobs = jobs_from_glob(args.batch, subject=None if args.subject_from_dir else args.subject,
                          captured_at=args.date)
    mode = args.ray or "in this process"
    print(f"building {len(jobs)} sessions into {library} ({'Ray ' + mode if args.ray else mode})",
          file=sys.stderr)
    t0 = time.perf_counter()
    outcomes = run_batch(jobs, library, settings, preview=_preview(args), ray=args.ray,
                         workers=args.workers, report=print_outcome)
    failed = [o for o in outcomes if not o.ok]
    if args.report:
        Path(args.report).write_text(json.dumps(
            [o.result.to_json() if o.ok else {"source": o.job.source, "subject": o.job.subject,
                                              "error": str(o.error), "stage": o.error.stage}
             for o in outcomes], indent=2, default=str) + "\n")
    print(f"built {len(outcomes) - len(failed)} of {len(outcomes)} sessions in "
          f"{time.perf_counter() - t0:.1f} s" + (f"; {len(failed)} failed" if failed else ""))
    return 1 if failed else 0


def cmd_rig(args) -> int:
    from dataclasses import replace

    from avatars import gltf
    from capture.rigging import RigSettings, rig_mesh
    from capture.rigging.orientation import UNIT_NAMES

    base = RigSettings()
    voxels = base.voxels if args.voxel is None else replace(base.voxels, voxel_size=args.voxel)
    settings = replace(base, up=args.up, front=args.front, units=args.units,
                       weights=replace(base.weights, method=args.weights), voxels=voxels)
    compress = _compression(args)

    def progress(stage, seconds):
        print(f"  {stage:<10} {seconds:7.2f} s", file=sys.stderr)

    if args.motions and _is_vrm(args.out):
        raise ValueError("--motions: a .vrm file holds no animations (VRM keeps motion apart)")
    avatar, report = rig_mesh(args.mesh, settings=settings, progress=progress)
    clips, motion = [], None
    if args.motions:
        from avatars.animation import motion_set_onto

        clips, motion = motion_set_onto(avatar)
        progress("motions", motion["seconds"])
    if _is_vrm(args.out):
        _write_vrm(args.out, avatar, Path(args.mesh).stem, args.author, args.texture, args.faces,
                   args.vrm_version)
    else:
        gltf.write(args.out, _for_glb(avatar, args.texture, args.faces), clips, compress=compress)
    if args.report:
        out = report.to_json() if motion is None else {**report.to_json(), "motions": motion}
        Path(args.report).write_text(json.dumps(out, indent=2, default=str))
    if args.preview:
        from runtime.preview import write_preview

        write_preview(avatar, args.preview)
    total = report.timings.get("total", sum(report.timings.values()))
    height = float(avatar.mesh.vertices[:, 1].max() - avatar.mesh.vertices[:, 1].min())
    read = [f"up {report.up}, facing {report.front}"]
    if report.units != "m":
        read.append(f"in {UNIT_NAMES[report.units]} (x{report.scale:g})")
    if report.floor_faces_removed:
        read.append(f"standing on a floor or base ({report.floor_faces_removed} triangles left out)")
    print(f"read {args.mesh} as {', '.join(read)}: {height:.3f} m tall",
          file=sys.stderr)
    print(f"rigged {args.mesh}: {avatar.mesh.vertex_count} vertices, {avatar.skeleton.joint_count} "
          f"joints, confidence {report.confidence:.2f}, {total:.2f} s -> {args.out}")
    return 0


def _report_run(what: str, out: dict) -> None:
    rec = f", recorded to {out['record']}" if out.get("record") else ""
    frames = out.get("frames")
    ms = out.get("frame_ms")
    timing = f", {ms:.1f} ms per frame" if isinstance(ms, (int, float)) else ""
    print(f"{what}: {frames} frames{timing}{rec}")


def cmd_play(args) -> int:
    from runtime.app import play

    motion = _one_clip(args.motion, _motion_store_at(args.motions_dir), "--motion") if args.motion else None
    out = play(args.avatar, clip=args.clip, record=args.record, frames=args.frames,
               window=args.window, size=args.size, motion=motion, skinning=_skinning(args))
    _report_run(f"played {args.avatar} ({out.get('clip')})", out)
    return 0


def cmd_crowd(args) -> int:
    from runtime.app import crowd

    motions = _crowd_motions(args.motion or (), args.motions_dir)
    out = crowd(library=args.library, count=args.count, seed=args.seed, window=args.window,
                record=args.record, frames=args.frames, size=args.size, captures=args.captures,
                gltf=tuple(args.gltf or ()), motions=motions, skinning=_skinning(args), scene=args.scene,
                groups=args.groups, trajectories=args.trajectories)
    _report_run(f"crowd of {out.get('count')} characters ({out.get('kinds')} avatars from "
                f"{out.get('source')})", out)
    if out.get("trajectories"):
        print(f"trajectories: {out['trajectories']}")
    return 0


def _crowd_motions(pairs, store_dir) -> dict:
    """{slot: Clip} from ``--motion SLOT=CLIP`` (a stored clip's name or a motion file)."""
    store = _motion_store_at(store_dir)
    out = {}
    for pair in pairs:
        slot, eq, source = pair.partition("=")
        if not eq or not slot or not source:
            raise ValueError(f"--motion {pair!r}: expected SLOT=CLIP, e.g. walk=walk02")
        out[slot] = _one_clip(source, store, f"--motion {pair!r}")
    return out


def cmd_bench_runtime(args) -> int:
    from runtime.app import bench_runtime

    bench_runtime(count=args.count, json=args.json, frames=args.frames, near=args.near,
                  size=args.size, library=args.library, skinning=_skinning(args), scene=args.scene)
    return 0


def _skinning(args) -> str:
    """The renderer's skinning method from ``--skinning`` (linear | dq)."""
    return {"linear": "linear", "dq": "dual_quaternion"}[args.skinning]


def cmd_reconstruct(args) -> int:
    from capture.reconstruct import ReconstructSettings, reconstruct

    settings = ReconstructSettings.fast() if args.fast else ReconstructSettings()
    report = reconstruct(args.session, args.out, settings, report_path=args.report)
    total = sum(report.stages.values())
    print(f"reconstructed {args.session}: {report.vertex_count} vertices, "
          f"{'watertight' if report.watertight else 'NOT watertight'}, {total:.1f} s "
          f"({', '.join(f'{k} {v:.1f} s' for k, v in report.stages.items())}) -> {args.out}")
    return 0


# ------------------------------------------------------------------ parser


#: ``--faces`` for a .vrm unless told otherwise: captures have 300-450K triangles (24 MB
#: as VRM); 70K keeps them within a millimetre of the full surface (1.0 mm p99 at 50K).
VRM_FACES = 70_000


def with_texture(parser):
    parser.add_argument("--texture", type=int, metavar="SIZE",
                        help="bake the vertex colours into a SIZE x SIZE texture (a power of two) for "
                             "tools whose materials ignore vertex colours (Unity's Standard and MToon "
                             "shaders: VRM applications); default 2048 for .vrm, none for .glb; 0: none")
    parser.add_argument("--faces", type=int, metavar="N",
                        help=f"simplify the mesh to about N triangles (VRM applications and game engines "
                             f"favour tens of thousands; a capture has hundreds of thousands); with "
                             f"--texture (or a .vrm) the texture shows the full mesh's colours; default "
                             f"{VRM_FACES} for .vrm, none for .glb; 0: none")
    parser.add_argument("--compress", choices=("meshopt",), default=None,
                        help="compress a .glb's geometry losslessly with meshopt (EXT_meshopt_compression: "
                             "about 2.6x smaller; three.js, Babylon.js, Godot and glTFast read it); "
                             "not for .vrm, which VRM applications would not open")


def with_mesh_frame(parser, what: str = ""):
    parser.add_argument("--up", default="y", choices=("y", "-y", "z", "-z", "x", "-x", "auto"),
                        help=f"the mesh's up axis, or auto: the axis with the feet at its bottom "
                             f"(default y){what}")
    parser.add_argument("--front", default="z", choices=("z", "-z", "x", "-x", "y", "-y", "auto"),
                        help=f"the way the character faces, or auto: the way its toes point "
                             f"(default z){what}")
    parser.add_argument("--units", default="auto", choices=("auto", "m", "dm", "cm", "mm", "in"),
                        help=f"the mesh's length unit; auto: metres unless the height says otherwise "
                             f"(the avatar is in metres){what}")
    return parser


def with_build_options(parser):
    parser.add_argument("--library", help="library folder (default $AVATAR_LIBRARY or ./avatar-library)")
    parser.add_argument("--name", help="display name for a new subject")
    parser.add_argument("--report", help="write the build's JSON report (stages, quality, measurements)")
    parser.add_argument("--fast", action="store_true", help="the reduced reconstruction (coarser, quicker)")
    parser.add_argument("--weights", default="heat", choices=("heat", "geodesic"))
    parser.add_argument("--keep-scans", action="store_true",
                        help="keep the reconstructed mesh and its report in the capture's scans/")
    parser.add_argument("--no-preview", action="store_true", help="no rendered preview.png")
    parser.add_argument("--no-motions", action="store_true",
                        help="do not store the retargeted default motions in avatar.glb")
    return parser


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avatar", description="rapid-avatar: scanned people, "
                                "rigged in minutes, animated by the thousand")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("inspect", help="counts, joints and animations of a glTF/GLB file")
    s.add_argument("file")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_inspect)

    s = sub.add_parser("validate", help="run the Khronos glTF validator")
    s.add_argument("files", nargs="+")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_validate)

    lib = sub.add_parser("library", help="the dated avatar library")
    lsub = lib.add_subparsers(dest="library_command", required=True)

    def with_lib(parser):
        parser.add_argument("--library", help="library folder (default $AVATAR_LIBRARY "
                            "or ./avatar-library)")
        parser.add_argument("--json", action="store_true")
        return parser

    with_lib(lsub.add_parser("list", help="subjects and their captures")).set_defaults(
        func=cmd_library_list)
    s = with_lib(lsub.add_parser("show", help="one subject's captures"))
    s.add_argument("subject")
    s.set_defaults(func=cmd_library_show)
    s = with_lib(lsub.add_parser("timeline", help="measurements per capture date, with the "
                                 "changes since the previous capture"))
    s.add_argument("subject")
    s.add_argument("--plot", metavar="OUT.png", help="write a matplotlib plot of the timeline")
    s.add_argument("--html", metavar="OUT.html", help="write a self-contained page: previews, "
                   "plot and table")
    s.add_argument("--csv", metavar="OUT.csv", help="write one row per capture: every figure in SI "
                   "units, then its change, for a spreadsheet")
    s.add_argument("--changes", action="store_true", help="with --html: a picture per capture of where "
                   "the body changed since the one before (as library compare --png)")
    s.add_argument("--proportions", action="store_true", help="with --changes: each earlier body given the "
                   "later one's bone lengths first (a growing child; as library compare --proportions)")
    s.add_argument("--trends", action="store_true", help="with --json: an object of the captures "
                   "and each measurement's trend (rate, 95%% interval, scatter)")
    s.set_defaults(func=cmd_library_timeline)
    s = with_lib(lsub.add_parser("add", help="add a rigged glTF/GLB as a capture (its animations kept)"))
    s.add_argument("file")
    s.add_argument("--subject", required=True)
    s.add_argument("--name", help="display name for a new subject")
    s.add_argument("--date", help="capture time, ISO 8601 (default now)")
    s.set_defaults(func=cmd_library_add)
    s = with_lib(lsub.add_parser("export", help="write a capture's avatar and its animations to a "
                                                "glTF/GLB file"))
    s.add_argument("subject")
    s.add_argument("out", help="OUT.glb / .gltf, or OUT.vrm: VRM 1.0, re-posed into the VRM T-pose "
                               "(no animations)")
    s.add_argument("--capture", help="capture id (default the latest)")
    s.add_argument("--author", action="append", help="VRM author (repeatable; default rapid-avatar)")
    s.add_argument("--vrm-version", choices=("1.0", "0.0"), default="1.0",
                   help="VRM 1.0 (default) or 0.x, for applications that read only the older version")
    with_texture(s)
    s.set_defaults(func=cmd_library_export)
    s = with_lib(lsub.add_parser("compare", help="where a subject's body changed between two captures: "
                                                 "signed distances per body region, and a picture"))
    s.add_argument("subject")
    s.add_argument("--before", help="the earlier capture's id (default the one before --after)")
    s.add_argument("--after", help="the later capture's id (default the latest)")
    s.add_argument("--png", help="write the later capture coloured by the change (front, back)")
    s.add_argument("--limit", type=float, default=20.0, help="mm at which the colours saturate (default 20)")
    s.add_argument("--proportions", action="store_true",
                   help="give the earlier body the later one's bone lengths first (a growing child: the "
                        "growth reads as bone lengths, the distances as girth)")
    s.set_defaults(func=cmd_library_compare)
    s = with_lib(lsub.add_parser("compress", help="store the captures added from now on compressed "
                                                  "(meshopt, lossless: about 0.4 of the size) or not"))
    s.add_argument("how", choices=("meshopt", "none"))
    s.set_defaults(func=cmd_library_compress)
    s = with_lib(lsub.add_parser("verify", help="read back every file of every capture and check "
                                                "it against the sha256 its capture.json records"))
    s.add_argument("subjects", nargs="*", metavar="SUBJECT", help="only these subjects (default all)")
    s.add_argument("--parse", action="store_true", help="also read each avatar.glb as glTF")
    s.set_defaults(func=cmd_library_verify)
    s = with_lib(lsub.add_parser("import", help="copy the captures of another library into this one "
                                                "(verified byte for byte; ones already here are skipped)"))
    s.add_argument("source", help="the other library's folder")
    s.add_argument("subjects", nargs="*", metavar="SUBJECT", help="only these subjects (default all)")
    s.set_defaults(func=cmd_library_import)
    s = with_lib(lsub.add_parser("remove", help="remove captures of a subject, or the subject with "
                                                "all its captures (asks first; --yes to skip)"))
    s.add_argument("subject")
    s.add_argument("--capture", action="append", metavar="ID",
                   help="remove this capture only (repeatable); without it the whole subject goes")
    s.add_argument("--yes", action="store_true", help="do not ask")
    s.set_defaults(func=cmd_library_remove)
    s = with_lib(lsub.add_parser("edit", help="change a subject's display name or notes"))
    s.add_argument("subject")
    s.add_argument("--name", help="the new display name")
    s.add_argument("--notes", help="the new notes (replacing the old)")
    s.set_defaults(func=cmd_library_edit)

    s = sub.add_parser("capture", help="record the four key poses (simulated or a real sensor)")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--simulate", metavar="SUBJECT",
                     help="a built-in virtual subject (human, makehuman-average_female, ...), a person "
                          "of the cast on a visit (ada, ben@1, cleo@2, dev) or a mesh file")
    src.add_argument("--device", choices=("kinect", "realsense", "azure"))
    s.add_argument("--session", required=True, help="folder for the recorded session (resumed if present)")
    s.add_argument("--frames-per-pose", type=int, default=200)
    s.add_argument("--seed", type=int, default=0, help="simulation seed")
    s.add_argument("--reduced", action="store_true", help="simulate at 320x240 (fast)")
    s.add_argument("--date", help="the session's date, ISO 8601 with an offset (default now); "
                   "its capture is dated by it")
    with_build_options(s)
    s.add_argument("--build", action="store_true", help="then build the session into the library "
                   "(as 'avatar build')")
    s.add_argument("--subject", help="library subject id (with --build)")
    s.set_defaults(func=cmd_capture)

    s = sub.add_parser("build", help="a recorded session -> rigged, animated avatar in the library, "
                       "as one dated capture")
    s.add_argument("source", nargs="?", help="a session folder (or an already reconstructed mesh file)")
    s.add_argument("--subject", help="library subject id (created when new)")
    s.add_argument("--date", help="capture date, ISO 8601 with an offset (default: the session's)")
    s.add_argument("--batch", metavar="GLOB", help="build every session folder matching GLOB (quote it)")
    s.add_argument("--subject-from-dir", action="store_true",
                   help="with --batch: subject id = session folder name up to '@' or '.'")
    s.add_argument("--ray", metavar="ADDRESS", help="with --batch: 'local' starts a local Ray, else a "
                   "cluster address (needs pip install '.[dist]')")
    s.add_argument("--workers", type=int, help="with --ray local: CPUs for Ray (default all)")
    with_build_options(s)
    with_mesh_frame(s, "; for a mesh file given as the source")
    s.set_defaults(func=cmd_build)

    s = sub.add_parser("reconstruct", help="a recorded session -> one watertight coloured mesh (PLY)")
    s.add_argument("session", help="the session folder written by 'avatar capture'")
    s.add_argument("-o", "--out", required=True, help="output mesh (.ply)")
    s.add_argument("--report", help="write a JSON report (timings, poses, residuals, mesh figures)")
    s.add_argument("--fast", action="store_true", help="the reduced configuration (coarser, quicker)")
    s.set_defaults(func=cmd_reconstruct)

    s = sub.add_parser("rig", help="rig a humanoid mesh (skeleton + skinning weights) into a GLB")
    s.add_argument("mesh", help=".ply, .obj or .glb (a rigged GLB is re-rigged from its mesh)")
    s.add_argument("-o", "--out", required=True, help="OUT.glb / .gltf, or OUT.vrm: VRM 1.0, re-posed "
                                                      "into the VRM T-pose")
    s.add_argument("--author", action="append", help="VRM author (repeatable; default rapid-avatar)")
    s.add_argument("--vrm-version", choices=("1.0", "0.0"), default="1.0",
                   help="VRM 1.0 (default) or 0.x, for applications that read only the older version")
    with_mesh_frame(s)
    s.add_argument("--weights", default="heat", choices=("heat", "geodesic"))
    s.add_argument("--voxel", type=float, help="voxel size in metres (default: 192 cells along the height)")
    s.add_argument("--report", help="write a JSON report (joints, timings, memory, confidence)")
    s.add_argument("--preview", help="render a front view PNG")
    s.add_argument("--motions", action="store_true",
                   help="store the default motion set (idle, walk, run, jump, turn), retargeted, "
                        "as the GLB's animations")
    with_texture(s)
    s.set_defaults(func=cmd_rig)

    def with_skinning(parser):
        parser.add_argument("--skinning", choices=("linear", "dq"), default="linear",
                            help="how a vertex blends its bones: linear (as glTF viewers do; default) "
                                 "or dq, dual quaternions (twisted and bent joints keep their girth)")

    def with_view(parser):
        parser.add_argument("--window", action="store_true", help="open a window (needs a display)")
        parser.add_argument("--record", help="headless recording: OUT.mp4 or a folder of PNGs")
        parser.add_argument("--frames", type=int, help="frames to render (default 90 headless)")
        parser.add_argument("--size", default="640x480", help="WIDTHxHEIGHT (default 640x480)")
        with_skinning(parser)
        return parser

    s = with_view(sub.add_parser("play", help="play one character, in a window or headless"))
    s.add_argument("avatar", help="a rigged .glb/.gltf")
    s.add_argument("--clip", help="a clip of the file, or a default clip (idle, walk, run, jump, turn)")
    s.add_argument("--motion", help="a stored clip's name or a motion file (.bvh, .glb, DeepMimic), "
                                    "retargeted onto the character")
    s.add_argument("--motions", dest="motions_dir", help="folder of imported motions (default "
                   "$AVATAR_MOTIONS or ./avatar-motions)")
    s.set_defaults(func=cmd_play)

    s = with_view(sub.add_parser("crowd", help="a crowd of everyone captured, walking, running, jumping"))
    s.add_argument("--library", help="library folder (default $AVATAR_LIBRARY or ./avatar-library)")
    s.add_argument("--count", type=int, default=200)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--captures", choices=("latest", "all"), default="latest",
                   help="each subject's latest capture, or all dates mixed")
    s.add_argument("--gltf", action="append", help="a rigged glTF character to add (repeatable)")
    s.add_argument("--motion", action="append", metavar="SLOT=CLIP",
                   help="replace a clip of the default set (idle, walk, run, jump, turn) with a stored "
                        "clip or a motion file, e.g. walk=walk02 (repeatable); walk, run and turn must "
                        "be one cycle (import with --trim A:B --loop)")
    s.add_argument("--motions", dest="motions_dir", help="folder of imported motions (default "
                   "$AVATAR_MOTIONS or ./avatar-motions)")
    s.add_argument("--scene", help="a scene file (JSON): obstacles (circles, boxes), waypoints, bounds, "
                                   "movers (carts on paths); the crowd walks between the waypoints around "
                                   "the obstacles and steps aside from the movers")
    s.add_argument("--groups", type=float, metavar="SHARE",
                   help="share of the people walking in groups of 2-4 (together, abreast, talking; "
                        "default 0.5; 0: everyone alone)")
    s.add_argument("--trajectories", metavar="OUT.csv",
                   help="write every character's position, heading, speed, group and waypoint at every "
                        "frame, for analysis")
    s.set_defaults(func=cmd_crowd)

    bench = sub.add_parser("bench", help="benchmarks")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    s = bsub.add_parser("runtime", help="CPU update and headless frame time per frame")
    s.add_argument("--count", type=int, default=1000)
    s.add_argument("--near", type=int, default=200, help="characters with IK and gaze")
    s.add_argument("--frames", type=int, default=60)
    s.add_argument("--size", default="640x480")
    s.add_argument("--library", help="use avatars from this library (default: CesiumMan-sized)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--scene", help="a scene file (obstacles, waypoints), as crowd takes")
    with_skinning(s)
    s.set_defaults(func=cmd_bench_runtime)

    mot = sub.add_parser("motions", help="motion clips: list, import, retarget")
    msub = mot.add_subparsers(dest="motions_command", required=True)

    def with_store(parser):
        parser.add_argument("--motions", help="folder of imported motions (default "
                            "$AVATAR_MOTIONS or ./avatar-motions)")
        return parser

    def with_bvh(parser):
        parser.add_argument("--scale", type=float, default=1.0,
                            help="BVH units to metres (CMU: 0.056444)")
        parser.add_argument("--up", choices=("y", "z"), default="y", help="the BVH file's up axis")
        parser.add_argument("--fps", type=float, help="override a BVH header's frame rate")
        return parser

    s = with_store(msub.add_parser("list", help="default and imported clips"))
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_motions_list)
    s = with_bvh(with_store(msub.add_parser("import", help="store a BVH/glTF/DeepMimic clip, "
                                            "optionally trimmed, mirrored, looped or in place")))
    s.add_argument("file", help="a .bvh/.glb/.gltf/.txt file, or a stored or default clip's name")
    s.add_argument("--name", required=True)
    s.add_argument("--force", action="store_true", help="replace a stored clip of that name")
    s.add_argument("--trim", metavar="START:END", help="keep these seconds (either may be empty: 2.5:)")
    s.add_argument("--mirror", action="store_true", help="swap left and right")
    s.add_argument("--loop", action="store_true", help="make a seamless loop, feet kept planted")
    s.add_argument("--loop-search", type=float, default=0.3, metavar="F",
                   help="with --loop: the largest fraction of the frames the loop's cut may drop "
                        "to find frames that match (default 0.3; 0: loop the frames as given)")
    s.add_argument("--in-place", action="store_true", help="remove the root's ground travel")
    s.set_defaults(func=cmd_motions_import)
    s = with_bvh(with_store(msub.add_parser(
        "export", help="write a motion as VRM Animation (.vrma), which VRM applications play on any VRM, "
                       "or as BVH (.bvh), on the canonical humanoid or on a character's own skeleton")))
    s.add_argument("source", help="a stored or default clip's name, or a .bvh/.glb/.gltf/.txt file")
    s.add_argument("out", help="OUT.vrma or OUT.bvh")
    s.add_argument("--onto", metavar="CHARACTER",
                   help="with .bvh: retarget onto this rigged character (.glb/.gltf/.vrm), "
                        "written on its skeleton")
    s.add_argument("--no-ik", action="store_true", help="with --onto: skip the foot-plant IK stage")
    s.add_argument("--units", choices=("cm", "m"), default="cm", help="a written BVH's units (default cm)")
    s.set_defaults(func=cmd_motions_export)
    s = with_bvh(with_store(msub.add_parser(
        "retarget", help="put a motion onto a rigged character and write a GLB")))
    s.add_argument("source", help="a .bvh/.glb/.gltf/.txt file or a clip name")
    s.add_argument("--onto", required=True, help="the rigged target character (.glb/.gltf)")
    s.add_argument("-o", "--out", required=True, help="output .glb/.gltf")
    s.add_argument("--no-ik", action="store_true", help="skip the foot-plant IK stage")
    s.add_argument("--no-arm-space", action="store_true",
                   help="keep the clip's arm swing as it is, even where the arms go into the torso")
    s.add_argument("--report", help="write a JSON report here")
    s.add_argument("--source-map", help="JSON {vrm_bone: joint} override for the source")
    s.add_argument("--target-map", help="JSON {vrm_bone: joint} override for the target")
    s.set_defaults(func=cmd_motions_retarget)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Package warnings (renormalised weights, left-out captures) as one 'note:' line."""
    print(f"note: {message}", file=sys.stderr)


#: Options whose values may be negative axes ("--front -z"), which argparse would
#: otherwise read as an unknown option.
_AXIS_OPTIONS = ("--up", "--front")


def _join_negative_axes(argv: list[str]) -> list[str]:
    """``--front -z`` -> ``--front=-z`` (for the options in :data:`_AXIS_OPTIONS`)."""
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in _AXIS_OPTIONS and i + 1 < len(argv) and argv[i + 1].lower() in ("-x", "-y", "-z"):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv=None) -> int:
    import warnings

    warnings.showwarning = _show_warning
    argv = _join_negative_axes(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        print(f"avatar: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("avatar: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
