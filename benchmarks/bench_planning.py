"""Planning benchmarks (issue 9): real human vertebrae and the phantom, invariance, time.

- Per screw on the four shared human vertebrae (``tests/data/anatomy``) and the phantom's
  T10-T15 and L1-L6 for three seeds: size, medial and sagittal angle, grade, margin (a pedicle
  the planner refuses is listed apart); beside the published transverse pedicle angles: human
  lumbar (Zindrick et al., Spine 1987;12:160-166: L1 ~11, L2 ~12, L3 ~14, L4 ~18, L5 ~30 deg),
  porcine per level (the phantom's sources, ``phantoms.porcine_morphometry``).
- Invariance: copies turned 10, 20, 30 deg about each axis and moved 500 mm: entry within 2 mm,
  axis within 3 deg, the same screw.
- Time to plan one vertebra (both pedicles, frame included) against loading it (the peer: the
  least any planner must do).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from benchmarks.common import ANATOMY, median_seconds, print_table
from navigation.formats.catalogue import load_catalogue
from navigation.formats.mesh import load_mesh
from navigation.planning.autoplan import plan_vertebra
from navigation.planning.levels import PUBLISHED_HUMAN, PUBLISHED_SOURCE
from phantoms.porcine_morphometry import PORCINE_LEVELS, morphometry
from phantoms.spine import build_phantom, write_phantom

PUBLISHED_MEDIAL_DEG = {"L1": 11, "L2": 12, "L3": 14, "L4": 18, "L5": 30}
SEEDS = (1, 2, 3)


def _vertebrae(tmp: Path) -> list[tuple[str, Path]]:
    out = [(f"human {lvl}", ANATOMY / f"human_mean_{lvl}.stl") for lvl in ("L2", "L3", "L4", "L5")]
    for seed in SEEDS:
        folder = tmp / f"seed{seed}"
        write_phantom(build_phantom(list(PORCINE_LEVELS), seed=seed), folder)
        out += [(f"pig s{seed} {lvl}", folder / f"{lvl}_outer.stl") for lvl in PORCINE_LEVELS]
    return out


def moved_copy(mesh, axis: str, deg: float) -> tuple[object, np.ndarray]:
    """A copy of a mesh turned ``deg`` about the axis ``axis`` of its file's frame and moved
    500 mm, and that transform (4, 4): the invariance benchmark's and tests' moved copies."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    T[:3, 3] = [500.0, -300.0, 200.0]
    moved = mesh.copy()
    moved.apply_transform(T)
    return moved, T


def _steps(a, b) -> int:
    """Catalogue steps between two planned screws (diameter steps + length steps)."""
    c = load_catalogue()
    return abs(
        c.diameters_mm.index(a.screw.diameter_mm) - c.diameters_mm.index(b.screw.diameter_mm)
    ) + abs(c.lengths_mm.index(a.screw.length_mm) - c.lengths_mm.index(b.screw.length_mm))


def _plan_all(vertebrae) -> tuple[dict, list, list, list]:
    """Each vertebra planned (name -> (mesh, trajectories)), with its wall and CPU time (all its
    threads: the figure a busy machine keeps) and its mesh's load time."""
    plans, times, cpus, loads = {}, [], [], []
    for name, path in vertebrae:
        mesh = load_mesh(path)
        t0, c0 = time.perf_counter(), time.process_time()
        plans[name] = (mesh, plan_vertebra(mesh, name.split()[-1]))
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        loads.append(median_seconds(lambda path=path: load_mesh(path), 1))
    return plans, times, cpus, loads


def _screw_rows(plans: dict):
    """The table's rows per side (human, pig s1 and any screw not graded A; refusals), the
    placed screws' grades and margins, the human medial angles by level, the refused sides."""
    rows, grades, margins, human_medial, refused = [], [], [], {}, []
    for name, (_, trajectories) in plans.items():
        for t in trajectories:
            i, m = t.info, t.info["margins"]
            if i["warnings"]:  # no screw meets the rule: refused, nothing placed
                refused.append(t.name)
                rows.append((f"{name} {i['side']}", "refused", i["warnings"][0], ""))
                continue
            grades.append(m["grade"])
            margins.append(m["margin_mm"])
            if name.startswith("human"):
                human_medial.setdefault(name.split()[-1], []).append(i["medial_angle_deg"])
            if name.startswith("human") or name.startswith("pig s1") or m["grade"] != "A":
                rows.append(
                    (
                        f"{name} {i['side']}",
                        f"{t.screw.name}, medial {i['medial_angle_deg']:.0f}, sagittal "
                        f"{i['sagittal_angle_deg']:.0f} deg",
                        f"grade {m['grade']}, margin {m['margin_mm']:.2f} mm",
                        f"published human {PUBLISHED_MEDIAL_DEG[name.split()[-1]]}"
                        if name.startswith("human")
                        else _porcine_angle(name.split()[-1]),
                    )
                )
    return rows, grades, margins, human_medial, refused


def _invariance(plans: dict) -> np.ndarray:
    """The human vertebrae and one pig level planned again as copies turned 10-30 deg about
    each axis: per screw, the entry's and the axis's change (mm, deg), the same screw, and the
    catalogue steps apart."""
    checks = []
    for name in [n for n in plans if n.startswith("human")] + ["pig s1 L3"]:
        mesh, base = plans[name]
        for axis in "xyz":
            for deg in (10.0, 20.0, 30.0):
                moved, T = moved_copy(mesh, axis, deg)
                for a, b in zip(base, plan_vertebra(moved, name.split()[-1]), strict=True):
                    de = np.linalg.norm(T[:3, :3] @ a.entry_ct + T[:3, 3] - b.entry_ct)
                    cos = np.clip((T[:3, :3] @ a.direction) @ b.direction, -1.0, 1.0)
                    checks.append(
                        (de, np.degrees(np.arccos(cos)), a.screw == b.screw, _steps(a, b))
                    )
    return np.array(checks, dtype=float)


def _summary(res: dict, grades, refused, human_medial, checks, plans) -> list[tuple]:
    medial = {k: float(np.mean(v)) for k, v in human_medial.items()}
    summary = [
        (
            f"all {len(grades)} screws placed ({len(plans)} vertebrae): grade A",
            f"{100 * res['grade_a']:.0f} %",
            f"smallest margin {res['margin_min']:.2f} mm; refused {len(refused)} pedicles "
            f"(no screw meets the rule): {', '.join(refused) or 'none'}",
            "100 %, >= 1.0 mm",
        ),
        (
            "human mean medial angle L2 / L3 / L4 / L5 (deg)",
            " / ".join(f"{medial.get(k, float('nan')):.0f}" for k in ("L2", "L3", "L4", "L5")),
            "published 12 / 14 / 18 / 30",
            "grows L1 -> L5",
        ),
        (
            f"invariance: {len(checks)} screws, copies turned 10-30 deg and moved 500 mm",
            f"{100 * res['invariant']:.0f} % within all three",
            f"entry median {res['entry_median']:.2f} / p90 {res['entry_p90']:.2f} mm; axis "
            f"median {res['angle_median']:.1f} / p90 {res['angle_p90']:.1f} deg; same screw "
            f"{100 * res['same_screw']:.0f} %",
            "2 mm, 3 deg, same screw",
        ),
        (
            "  of which: entry and axis within 2 mm and 3 deg",
            f"{100 * res['pose_invariant']:.0f} %",
            f"screw the same or one catalogue step apart: {100 * res['one_step']:.0f} %",
            "a size step: a margin within a hair of the rule",
        ),
        (
            "plan one vertebra, both pedicles, frame included (s)",
            f"median {res['plan_s']:.2f}, max {res['plan_max_s']:.2f}",
            f"CPU median {res['plan_cpu_s']:.2f}; loading the mesh {res['load_s']:.2f} "
            f"(x{res['plan_s'] / res['load_s']:.0f})",
            "<= 2 s",
        ),
    ]
    return summary


def run() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        plans, times, cpus, loads = _plan_all(_vertebrae(Path(tmp)))
        rows, grades, margins, human_medial, refused = _screw_rows(plans)
        checks = _invariance(plans)
    ok = (checks[:, 0] < 2.0) & (checks[:, 1] < 3.0) & (checks[:, 2] > 0)
    res = {
        "plan_s": float(np.median(times)),
        "plan_max_s": float(np.max(times)),
        "plan_cpu_s": float(np.median(cpus)),
        "load_s": float(np.median(loads)),
        "grade_a": float(np.mean([g == "A" for g in grades])),
        "margin_min": float(np.min(margins)),
        "invariant": float(np.mean(ok)),
        "entry_median": float(np.median(checks[:, 0])),
        "entry_p90": float(np.percentile(checks[:, 0], 90)),
        "angle_median": float(np.median(checks[:, 1])),
        "angle_p90": float(np.percentile(checks[:, 1], 90)),
        "same_screw": float(np.mean(checks[:, 2])),
        "pose_invariant": float(np.mean((checks[:, 0] < 2.0) & (checks[:, 1] < 3.0))),
        "one_step": float(np.mean(checks[:, 3] <= 1)),
    }
    summary = _summary(res, grades, refused, human_medial, checks, plans)
    print_table("Planning on real and phantom vertebrae (issue 9)", rows + summary)
    print_table(
        "The surgeon's table: plans beside the published range (issue 36)", _published(plans)
    )
    res.update(run_spine())
    return res


def _published(plans: dict) -> list[tuple[str, str, str, str]]:
    """The surgeon's table (issue 36), per level and side: the chosen screw, its medial and
    sagittal angles, beside the published range for the level (human: Zindrick 1987 and
    Ebraheim 1997, :data:`navigation.planning.levels.PUBLISHED_HUMAN`; pig: Busscher 2010 / Dath
    2007
    as the phantom reads them), flagged where outside; the plan's own notes say why."""
    rows = []
    for name, (_, trajectories) in plans.items():
        if not (name.startswith("human") or name.startswith("pig s1")):
            continue
        level = name.split()[-1]
        if name.startswith("human"):
            mean, (lo, hi), width, axis = PUBLISHED_HUMAN[level][0], *PUBLISHED_HUMAN[level][1:]
            published = (
                f"{PUBLISHED_SOURCE[level[0]]}: medial {mean:.0f} ({lo:.0f}-{hi:.0f}), width "
                f"{width:.1f} mm, axis {axis:.0f} mm"
            )
        else:
            ref = morphometry(level)
            lo, hi = ref.range("pedicle_angle_deg", 2.0)
            source = "Busscher 2010" if level.startswith("T") else "Dath 2007"
            published = (
                f"{source} (phantom): medial {ref.mean['pedicle_angle_deg']:.0f} "
                f"({lo:.0f}-{hi:.0f}), width {ref.mean['pedicle_width']:.1f} mm"
            )
        for t in trajectories:
            i = t.info
            medial, sagittal = i["medial_angle_deg"], i["sagittal_angle_deg"]
            flags = [f"medial outside {lo:.0f}-{hi:.0f}"] if not lo <= medial <= hi else []
            flags += ["diverging"] if medial < 0.0 else []
            flags += (
                ["under the minimum"] if t.screw.length_mm < i["sizing"]["length_min_mm"] else []
            )
            screw = f"refused (best {t.screw.name})" if i["warnings"] else t.screw.name
            rows.append(
                (
                    f"{name} {i['side']}",
                    f"{screw}, medial {medial:.0f}, sagittal {sagittal:.0f} deg (min length "
                    f"{i['sizing']['length_min_mm']:.0f} mm)",
                    published,
                    "FLAG: " + "; ".join(flags) if flags else "within",
                )
            )
    return rows


def _porcine_angle(level: str) -> str:
    """The phantom's source for a porcine level's transverse pedicle angle (deg)."""
    ref = morphometry(level)
    lo, hi = ref.range("pedicle_angle_deg")
    return f"medial {ref.mean['pedicle_angle_deg']:.0f} ({lo:.0f}-{hi:.0f})"


def _spine_map(folder: Path) -> Path:
    """An eight-level label map (TotalSegmentator numbering) for timing: the four shared human
    vertebrae as L2-L5 where they lie in the mean spine, and the same four moved one spine
    section up as T10-L1 (lumbar shapes under thoracic names: a timing case, not anatomy)."""
    from navigation.planning.labelmap import LABEL_SCHEMES
    from phantoms.volumes import write_label_map

    ts = LABEL_SCHEMES["totalsegmentator"]
    real = [load_mesh(ANATOMY / f"human_mean_{lvl}.stl") for lvl in ("L2", "L3", "L4", "L5")]
    span = real[0].centroid[2] - real[-1].centroid[2]
    meshes = []
    for names, shift in (
        (("T10", "T11", "T12", "L1"), span * 4 / 3),
        (("L2", "L3", "L4", "L5"), 0),
    ):
        for mesh, level in zip(real, names, strict=True):
            moved = mesh.copy()
            moved.apply_translation([0.0, 0.0, shift])
            meshes.append((moved, ts[level]))
    path = folder / "spine_T10_L5.nii.gz"
    write_label_map(meshes, path, voxel=0.8)
    return path


def run_spine() -> dict[str, float]:
    """``plan --seg MAP --levels T10-L5``: the whole command's wall time (two processes)
    against the same levels planned one after another in one process."""
    import subprocess

    from navigation.planning.autoplan import plan_vertebra_full
    from navigation.planning.labelmap import LABEL_SCHEMES, read_label_map, surface_of

    with tempfile.TemporaryDirectory() as tmp:
        seg = _spine_map(Path(tmp))
        exe = str(Path(sys.executable).parent / "spine-nav")
        cmd = [exe, "plan", "--seg", str(seg), "--levels"]
        cmd += ["T10-L5", "--label-scheme", "totalsegmentator", "--auto"]
        walls, cpus = [], []
        for k in range(2):
            t0, c0 = time.perf_counter(), _children_cpu()
            r = subprocess.run([*cmd, "--out", f"{tmp}/p{k}.json"], capture_output=True, text=True)
            walls.append(time.perf_counter() - t0)
            cpus.append(_children_cpu() - c0)
            assert r.returncode == 0, r.stderr
        planned = r.stdout.strip().splitlines()[-2]

        def serial() -> None:
            data, affine = read_label_map(seg)
            for name in ("T10", "T11", "T12", "L1", "L2", "L3", "L4", "L5"):
                value = LABEL_SCHEMES["totalsegmentator"][name]
                plan_vertebra_full(surface_of(data, affine, value, name, "x").mesh, name)

        t0 = time.perf_counter()
        serial()
        peer = time.perf_counter() - t0
    wall, cpu = float(np.median(walls)), float(np.median(cpus))
    print_table(
        "A whole spine from one label map (issue 21)",
        [
            (
                "plan --seg --levels T10-L5 (8 levels), the command's wall time (s)",
                f"{wall:.1f}",
                f"CPU {cpu:.1f} (the command and its workers); one process, level by level, "
                f"no start-up: {peer:.1f} (x{peer / wall:.2f})",
                "<= 12 s",
            ),
            ("  what it printed", planned, "", ""),
        ],
    )
    return {"spine_s": wall, "spine_cpu_s": cpu, "spine_serial_s": peer}


def _children_cpu() -> float:
    """CPU seconds (user + system) of the finished child processes and theirs."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def spine_side_by_side(other: Path, rounds: int = 3) -> dict[str, float]:
    """``plan --seg MAP --levels T10-L5``, this code against the code in the folder ``other``
    (e.g. ``git worktree add --detach ../base main``), run alternately ``rounds`` times each
    under the same load (this, other; other, this; ...: a load that falls or rises over the
    run favours neither), one fresh command each (its imports, its children): medians of the
    wall and CPU time (user + system of the command and its children: what a loaded machine
    keeps), and whether the two plan files are byte for byte the same."""
    import subprocess

    code = "import sys; from workflow.cli import main; sys.exit(main())"
    here = Path(__file__).resolve().parents[1]
    copies = {"this": here, "other": Path(other).resolve()}
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in copies}
    with tempfile.TemporaryDirectory() as tmp:
        seg = _spine_map(Path(tmp))
        args = ["plan", "--seg", str(seg), "--levels", "T10-L5", "--label-scheme"]
        args += ["totalsegmentator", "--auto", "--out"]
        for k in range(rounds):
            for name, folder in list(copies.items())[:: 1 if k % 2 == 0 else -1]:  # ABBA
                env = {**os.environ, "PYTHONPATH": str(folder)}
                t0, c0 = time.perf_counter(), _children_cpu()
                r = subprocess.run(
                    [sys.executable, "-c", code, *args, f"{tmp}/{name}{k}.json"],
                    cwd=folder,
                    env=env,
                    capture_output=True,
                    text=True,
                )
                times[name].append((time.perf_counter() - t0, _children_cpu() - c0))
                assert r.returncode == 0, r.stderr
                print(
                    f"round {k} {name}: wall {times[name][-1][0]:.1f} s, CPU "
                    f"{times[name][-1][1]:.1f} s",
                    flush=True,
                )
        same = all(
            Path(f"{tmp}/this{k}.json").read_bytes() == Path(f"{tmp}/other{k}.json").read_bytes()
            for k in range(rounds)
        )
    med = {n: np.median(np.array(v), axis=0) for n, v in times.items()}
    print_table(
        f"plan --seg --levels T10-L5: this code against {other} ({rounds} alternating runs)",
        [
            (
                "wall (s), median",
                f"{med['this'][0]:.1f}",
                f"{med['other'][0]:.1f} (x{med['other'][0] / med['this'][0]:.2f})",
                "<= 12 s",
            ),
            (
                "CPU (s, the command and its children), median",
                f"{med['this'][1]:.1f}",
                f"{med['other'][1]:.1f} (x{med['other'][1] / med['this'][1]:.2f})",
                "-",
            ),
            ("plan files byte for byte the same", "yes" if same else "NO", "", "yes"),
        ],
    )
    return {"this_s": med["this"][0], "other_s": med["other"][0], "same": float(same)}


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--against":  # side by side with another copy
        spine_side_by_side(Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 3)
    else:
        run()
