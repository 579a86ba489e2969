"""Motion timings (printed, never asserted).

    python benchmarks/bench_motions.py [--repeats 50] [--threads 2]

1. One runtime frame for a crowd: sample 2 clip layers per character (nlerp), blend
   them, forward kinematics to float32 bone matrices, for N = 1,000 and 10,000
   characters of a 25-joint humanoid. Three pipelines: the plain numpy reference
   (ClipBank numpy + ``forward_kinematics``, float64 4x4 products per joint, as measured
   in issue 3), the numpy fast path (level-by-level struct-of-arrays float32 FK) and the
   compiled fast path (numba, 1 and 2 threads). Goal: 1,000 characters <= 1 ms on 2 cores.
2. Retargeting 10 s of 120 fps capture onto one skeleton, stage 2 (foot-plant IK)
   included: CMU 131_01 (start, walk, stop) extended to 1,200 frames, onto the canonical
   skeleton with 20 % longer legs and onto the MakeHuman default rig (163 joints), when
   ``../shared/data`` is there; else a synthetic clip. Goal <= 0.5 s.
3. IK solves per second: analytic two-bone leg IK (batch of 10,000, FK included) and
   damped least squares on a 3-joint arm chain (batch of 1,000, 10 iterations).

Each figure is the median of ``--repeats`` runs (time.perf_counter) after a warm-up.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from motions import Clip, Skeleton, canonical_skeleton, forward_kinematics, kinematics, quat  # noqa: E402
from motions.ik import dls_ik, two_bone_ik  # noqa: E402
from motions.kinematics import FastFK, global_pose  # noqa: E402
from motions.ops import ClipBank  # noqa: E402
from motions.retarget import retarget  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def humanoid_25() -> Skeleton:
    """The canonical humanoid plus jaw and eyes: 25 joints, as in the issue's figure."""
    can = canonical_skeleton()
    head = can.index["head"]
    names = list(can.names) + ["jaw", "leftEye", "rightEye"]
    parents = list(can.parents) + [head, head, head]
    trans = np.vstack([can.rest_translation, [[0, -0.05, 0.08], [0.03, 0.07, 0.09], [-0.03, 0.07, 0.09]]])
    return Skeleton(names, parents, trans, np.tile(quat.IDENTITY, (len(names), 1)))


def smooth_clip(sk: Skeleton, frames: int, fps: float, seed: int) -> Clip:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    freq = rng.uniform(0.3, 1.5, (sk.joint_count, 3))
    phase = rng.uniform(0, 2 * np.pi, (sk.joint_count, 3))
    rv = 0.5 * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    rot = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(frames, sk.joint_count, 4)
    root = sk.rest_translation[0] + np.column_stack([np.zeros(frames), 0.02 * np.sin(6 * t), 1.3 * t])
    return Clip(sk, fps, rot, root, name=f"clip{seed}")


def _crowd_rows(n, sk, clips, banks, fks, repeats, threads):
    rng = np.random.default_rng(n)
    idx = rng.integers(0, len(clips), (n, 2))
    times = rng.uniform(0, 2.0, (n, 2))
    w = rng.uniform(0.1, 1.0, (n, 2))
    pose = (np.empty((n, sk.joint_count, 4), np.float32), np.empty((n, 3), np.float32))
    mats = np.empty((n, sk.joint_count, 4, 4), np.float32)
    rows = []
    bank = banks["numpy"]
    rot, root = bank.sample(idx, times, w)
    few = max(repeats // 5, 3)
    s_np = median_ms(lambda: bank.sample(idx, times, w, out=pose), few)
    f_ref = median_ms(lambda: forward_kinematics(sk, rot, root).astype(np.float32), few)
    rows.append(("numpy reference (float64 4x4)", s_np, f_ref))
    f_np = median_ms(lambda: fks["numpy"](rot, root, out=mats), repeats)
    rows.append(("numpy fast (levels, float32)", s_np, f_np))
    if "numba" in banks:
        import numba

        for t in sorted({1, min(threads, numba.config.NUMBA_NUM_THREADS)}):
            banks["numba"].threads = fks["numba"].threads = t
            s_nb = median_ms(lambda: banks["numba"].sample(idx, times, w, out=pose), repeats)
            f_nb = median_ms(lambda: fks["numba"](pose[0], pose[1], out=mats), repeats)
            rows.append((f"numba, {t} thread{'s' if t > 1 else ''}", s_nb, f_nb))
        banks["numba"].threads = fks["numba"].threads = None
        s_nb = median_ms(lambda: banks["numba"].sample(idx, times, w, out=pose), repeats)
        f_nb = median_ms(lambda: fks["numba"](pose[0], pose[1], out=mats), repeats)
        rows.append(("numba, default threads", s_nb, f_nb))
    return rows


def crowd(repeats: int, threads: int) -> None:
    sk = humanoid_25()
    clips = [smooth_clip(sk, 61, 30.0, s) for s in range(4)]
    print(f"\n1. sample + blend (2 layers) + FK, {sk.joint_count} joints, {len(clips)} clips in the bank")
    have = kinematics.have_numba()
    banks = {"numpy": ClipBank(clips, backend="numpy")}
    fks = {"numpy": FastFK(sk, "numpy")}
    if have:
        banks["numba"] = ClipBank(clips, backend="numba")
        fks["numba"] = FastFK(sk, "numba")
    print(f"   {'N':>6}  {'pipeline':<28} {'sample+blend':>12} {'FK':>9} {'total':>9}  (ms per frame)")
    for n in (1_000, 10_000):
        for name, s_ms, f_ms in _crowd_rows(n, sk, clips, banks, fks, repeats, threads):
            print(f"   {n:>6}  {name:<28} {s_ms:>12.3f} {f_ms:>9.3f} {s_ms + f_ms:>9.3f}")
    if not have:
        print("   (numba not installed: only the numpy pipelines ran)")


def capture_10s() -> tuple[Clip, str]:
    if SHARED.is_dir():
        from motions import bvh

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = bvh.read(SHARED / "bvh/cmu/cmu_131_01_start_walk_stop.bvh", scale=0.056444)
        extra = 1200 - c.frame_count
        shift = c.root_translation[-1] - c.root_translation[0]
        rot = np.concatenate([c.rotations, c.rotations[:extra]])
        root = np.concatenate([c.root_translation, c.root_translation[:extra] + shift * [1, 0, 1]])
        return Clip(c.skeleton, c.fps, rot, root, name="cmu_131_01 x1.2"), "CMU 131_01 (31 joints)"
    sk = canonical_skeleton()
    return smooth_clip(sk, 1200, 120.0, 7), "synthetic (22 joints; ../shared/data absent)"


def retargeting(repeats: int) -> None:
    clip, what = capture_10s()
    print(f"\n2. retarget {clip.frame_count} frames ({clip.duration:.1f} s at {clip.fps:g} fps) of {what}")
    can = canonical_skeleton()
    tr = can.rest_translation.copy()
    for n in ("leftLowerLeg", "leftFoot", "rightLowerLeg", "rightFoot"):
        tr[can.index[n]] *= 1.2
    targets = {"canonical, legs +20 %": Skeleton(can.names, can.parents, tr, can.rest_rotation)}
    if SHARED.is_dir():
        from motions import makehuman

        rig = SHARED / "makehuman/rig.default.json"
        targets["MakeHuman default rig (163 joints)"] = makehuman.load_rig(rig)
    from motions.retarget import default_map

    smap = default_map(clip.skeleton)
    for name, target in targets.items():
        tmap = default_map(target)
        retarget(clip, target, smap, tmap)
        best = None
        runs = []
        for _ in range(max(repeats // 10, 3)):
            out, report = retarget(clip, target, smap, tmap)
            runs.append(report.timings["total"])
            best = report if best is None or report.timings["total"] <= min(runs) else best
        stages = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in best.timings.items() if k != "total")
        print(f"   onto {name}: median {np.median(runs) * 1e3:.1f} ms  ({stages} ms)")
        print(f"      sliding before/after IK (mm/frame, L R): "
              f"{np.round(best.sliding_before_mm, 2).tolist()} / "
              f"{np.round(best.sliding_after_mm, 3).tolist()}; plants {best.plants}; bone direction error "
              f"mean {best.direction_error_mean_deg:.3f} max {best.direction_error_max_deg:.3f} deg")


def ik_rates(repeats: int) -> None:
    print("\n3. IK solves per second")
    sk = canonical_skeleton()
    rng = np.random.default_rng(0)
    n = 10_000
    rot = np.tile(quat.IDENTITY, (n, sk.joint_count, 1))
    root = np.tile([0.0, 0.93, 0.0], (n, 1))
    _, p = global_pose(sk, rot, root)
    target = p[:, sk.index["leftFoot"]] + rng.normal(0, 0.15, (n, 3))
    leg = ("leftUpperLeg", "leftLowerLeg", "leftFoot")
    ms = median_ms(lambda: two_bone_ik(sk, rot, root, leg, target), max(repeats // 5, 3))
    print(f"   two-bone leg IK, batch {n:,}: {ms:.1f} ms -> {n / ms * 1e3:,.0f} solves/s "
          f"(FK and pole included)")
    m = 1_000
    arm = ["leftShoulder", "leftUpperArm", "leftLowerArm"]
    from scipy.spatial.transform import Rotation

    posed = rot[:m].copy()   # targets from random poses of the chain, so all are reachable
    for j in arm:
        posed[:, sk.index[j]] = Rotation.from_rotvec(rng.normal(0, 0.5, (m, 3))).as_quat()
    _, p = global_pose(sk, posed, None)
    tgt = p[:, sk.index["leftHand"]]
    ms = median_ms(lambda: dls_ik(sk, rot[:m], None, arm, "leftHand", tgt, iterations=10, tolerance=0.0),
                   max(repeats // 5, 3))
    _, err = dls_ik(sk, rot[:m], None, arm, "leftHand", tgt, iterations=10, tolerance=0.0)
    print(f"   DLS, 3-joint arm, batch {m:,}, 10 iterations: {ms:.1f} ms -> {m / ms * 1e3:,.0f} solves/s "
          f"(median error {np.median(err) * 1e3:.2f} mm)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2, help="numba threads for the crowd frame")
    args = ap.parse_args(argv)
    have = kinematics.have_numba()
    numba_v = ""
    if have:
        import numba

        numba_v = f", numba {numba.__version__} (up to {numba.config.NUMBA_NUM_THREADS} threads)"
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs; Python {platform.python_version()}, numpy {np.__version__}{numba_v}")
    crowd(args.repeats, args.threads)
    retargeting(args.repeats)
    ik_rates(args.repeats)


if __name__ == "__main__":
    main()
