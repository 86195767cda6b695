#!/usr/bin/env python3
"""The template builders petscavg is compared with, run by `scripts/bench --peers`.

    .venv-peers/bin/python scripts/peers.py {ants,greedy} INPUTS.npz RESULT.json [--iterations 3]

INPUTS.npz holds `masks` (n, ny, nx) or (n, nz, ny, nx), 0/1 rasters in C order, and `spacing`
in (x, y[, z]) order: petscavg's own resampled input masks (mask_i > 1/2 of its average.h5), so
every tool starts from the same rasters in the same frame. RESULT.json gets the Dice of each
input carried onto the tool's template (warped input > 1/2 against template > 1/2), the seconds
of each phase and the tool's version. Threads: ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS (set by
scripts/bench). This file runs in the peers' own virtual environment (antspyx, picsl_greedy,
SimpleITK, numpy), never in the project's .venv.
"""
import time

T_START = time.perf_counter()  # before the heavy imports: the peers' import time counts

import argparse  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402

import numpy as np  # noqa: E402


def dice(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    total = int(a.sum()) + int(b.sum())
    return 2.0 * int((a & b).sum()) / total if total else 0.0  # nothing left: a failure


def run_ants(masks: np.ndarray, spacing, iterations: int) -> dict:
    """ANTsPy: ants.build_template (SyN), then each input registered to the final template.

    build_template returns only the template image, and the transforms of its last iteration
    map the inputs onto the template *before* its last shape update, so each input is
    registered again (SyN, ANTsPy's defaults) to the final template; its warpedmovout is the
    input carried onto the template. Both phases are timed (template_s, warp_s)."""
    import ants

    t0 = time.perf_counter()
    # ANTs arrays are indexed (x, y[, z]): the transpose of the C-order (z, y, x) rasters.
    images = [ants.from_numpy(np.ascontiguousarray(m.T, dtype=np.float32),
                              spacing=tuple(float(s) for s in spacing)) for m in masks]
    t1 = time.perf_counter()
    template = ants.build_template(image_list=images, iterations=iterations,
                                   type_of_transform="SyN")
    t2 = time.perf_counter()
    tmask = template.numpy() > 0.5
    dices = []
    for img in images:
        reg = ants.registration(fixed=template, moving=img, type_of_transform="SyN")
        dices.append(dice(reg["warpedmovout"].numpy() > 0.5, tmask))
    t3 = time.perf_counter()
    return dict(tool="ANTsPy", version=ants.__version__, dice=dices,
                template_fraction=float(tmask.mean()), import_s=t0 - T_START,
                template_s=t2 - t1, warp_s=t3 - t2,
                method=f"ants.build_template(iterations={iterations}, type_of_transform='SyN'), "
                       "then ants.registration(SyN) of each input to the final template")


def run_greedy(masks: np.ndarray, spacing, iterations: int) -> dict:
    """Greedy: template = mean of the inputs; `iterations` times {each input: affine
    registration to the current template, deformable registration initialised with it,
    reslice onto the template; new template = mean of the resliced}. Images stay in memory
    (SimpleITK images passed to picsl_greedy by name)."""
    import SimpleITK as sitk
    import picsl_greedy

    d = masks.ndim - 1
    G = picsl_greedy.Greedy2D if d == 2 else picsl_greedy.Greedy3D
    threads = os.environ.get("ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS", "2")

    def image(a: np.ndarray):
        im = sitk.GetImageFromArray(np.asarray(a, np.float32))  # C order (z, y, x) -> (x, y, z)
        im.SetSpacing(tuple(float(s) for s in spacing))
        return im

    # -dof: Greedy's codes are 6 = rigid, 7 = similarity, 12 = affine in 2D as in 3D, so
    # 12 gives the full affine map in both dimensions.
    common = f"-d {d} -threads {threads} -V 0"
    affine = f"{common} -i tmpl mov -a -dof 12 -ia-image-centers -n 100x50x10 -m SSD -o aff"
    deformable = f"{common} -i tmpl mov -it aff -n 100x50x10 -s 2vox 0.5vox -m SSD -o warp"
    reslice = f"{common} -rf tmpl -rm mov resliced -r warp aff"
    t0 = time.perf_counter()
    inputs = [image(m) for m in masks]
    mean = masks.mean(axis=0)
    resliced = []
    for _ in range(iterations):
        template = image(mean)
        resliced = []
        for mov in inputs:
            g = G()
            out = io.StringIO()
            g.execute(affine, tmpl=template, mov=mov, aff=None, out=out, err=out)
            g.execute(deformable, warp=None, out=out, err=out)
            g.execute(reslice, resliced=None, out=out, err=out)
            resliced.append(sitk.GetArrayFromImage(g["resliced"]))
        mean = np.mean(resliced, axis=0)
    t1 = time.perf_counter()
    tmask = mean > 0.5
    return dict(tool="Greedy", version=_version("picsl_greedy"), dice=[dice(r > 0.5, tmask) for r in resliced],
                template_fraction=float(tmask.mean()), import_s=t0 - T_START, template_s=t1 - t0,
                method=f"{iterations} x (greedy -a -dof 12 -ia-image-centers -m SSD; "
                       "greedy -it aff -n 100x50x10 -s 2vox 0.5vox -m SSD; reslice) to the "
                       "running mean, started from the mean of the inputs")


def _version(dist: str) -> str:
    from importlib.metadata import version

    try:
        return version(dist)
    except Exception:  # noqa: BLE001 - a version is information, not a requirement
        return "?"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tool", choices=("ants", "greedy"))
    ap.add_argument("inputs", help="npz with masks and spacing")
    ap.add_argument("result", help="JSON file to write")
    ap.add_argument("--iterations", type=int, default=3)
    args = ap.parse_args()
    with np.load(args.inputs) as z:
        masks = (z["masks"] > 0.5).astype(np.float32)
        spacing = [float(s) for s in z["spacing"]]
    run = run_ants if args.tool == "ants" else run_greedy
    result = run(masks, spacing, args.iterations)
    import SimpleITK as sitk

    result.update(simpleitk=sitk.Version_VersionString(), seconds=time.perf_counter() - T_START,
                  threads=os.environ.get("ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS"))
    with open(args.result, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
