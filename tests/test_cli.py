"""The command-line program, run as a user runs it (a subprocess, 1 and 2 ranks)."""

import glob
import json
import os
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from problems import bend_angle, run_cli

from petscavg.output.atomic import PARTIAL_PREFIX, partial_name

SMALL = ["-level", "5", "-coarse_level", "4", "-max_it", "6", "-figures", "0"]


def leftover_partials(folder) -> list:
    """Files or folders under ``folder`` (recursively) still carrying the temporary name of
    an unfinished write (petscavg.output.atomic)."""
    return sorted(str(p) for p in folder.rglob(PARTIAL_PREFIX + "*"))


def test_partial_names_are_what_the_check_looks_for(tmp_path):
    """leftover_partials finds the writers' temporary names, also in subfolders."""
    (tmp_path / "sub").mkdir()
    assert leftover_partials(tmp_path) == []
    for name in ("average.h5", "sub/step_0000.h5"):
        with open(partial_name(str(tmp_path / name)), "w"):
            pass
    assert leftover_partials(tmp_path) == [str(tmp_path / ".partial-average.h5"),
                                           str(tmp_path / "sub" / ".partial-step_0000.h5")]


@pytest.mark.parametrize("ranks", [1, 2])
@pytest.mark.parametrize("args, message", [
    (["-elastic_domain", "rubber"], "-elastic_domain rubber"),
    (["-weights", "1,-1"], "non-negative"),
    (["-weights", "1,2,3"], "3 weights for 2 shapes"),
    (["-eps_factor", "0"], "-eps_factor"),
    (["-mu", "-1"], "-mu"),
    (["-level", "3"], "below -coarse_level"),
    (["-level", "five"], "expected an integer"),
    (["-shapes", "bar:abc"], "angle must be a number"),
    (["-shapes", "blob:3"], "no such file"),
    (["-descent", "newton"], "-descent newton"),
])
def test_bad_input_one_line_per_rank(tmp_path, ranks, args, message):
    result = run_cli(["-outdir", str(tmp_path / "out"), *args], ranks=ranks, timeout=120)
    assert result.returncode != 0
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: error:")]
    assert len(lines) == ranks, result.stderr
    assert all(message in ln for ln in lines), lines
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "summary.json").exists()


def test_help():
    result = run_cli(["-help"])
    assert result.returncode == 0
    assert "-coarse_level" in result.stdout and "average.xdmf" in result.stdout


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory):
    """The default bars at 33^2 on 1 and 2 ranks."""
    out = {}
    for ranks in (1, 2):
        outdir = tmp_path_factory.mktemp(f"bars{ranks}")
        result = run_cli(["-outdir", str(outdir), *SMALL], ranks=ranks)
        assert result.returncode == 0, result.stderr
        out[ranks] = (outdir, result)
    return out


def test_output_contract(small_runs):
    outdir, result = small_runs[2]
    assert "L5 it   1" in result.stdout  # one progress line per alternation
    for stem in ("average", "average_level4", "average_level5"):
        assert (outdir / f"{stem}.h5").exists() and (outdir / f"{stem}.xdmf").exists()
    assert leftover_partials(outdir) == []
    with h5py.File(outdir / "average.h5", "r") as f:
        n = 33
        assert f["V"].shape == (n, n)
        for i in (0, 1):
            assert f[f"input_{i}"].shape == (n, n)
            assert f[f"mask_{i}"].shape == (n, n)
            assert f[f"displacement_{i}"].shape == (n, n, 3)
            assert np.all(f[f"displacement_{i}"][..., 2] == 0)
            for name in ("det", "length", "energy_density"):
                assert f[f"{name}_{i}"].shape == (n - 1, n - 1)
            assert np.all(f[f"det_{i}"][...] > 0)
        assert f.attrs["level"] == 5 and f.attrs["dimension"] == 2
        assert np.allclose(f.attrs["spacing"], 1 / 32) and np.allclose(f.attrs["origin"], 0)
        params = json.loads(f.attrs["parameters"])
        assert params["gamma"] == 1e7
        # the soft exterior: V ~ 1 far from the shapes, masks in [0, 1]
        assert 0.95 < f["V"][0, 0] <= 1.0 + 1e-9
        assert f["mask_0"][...].min() >= 0 and f["mask_0"][...].max() <= 1
    root = ET.parse(outdir / "average.xdmf").getroot()
    topo = root.find(".//Topology")
    assert topo.get("TopologyType") == "3DCoRectMesh" and topo.get("Dimensions") == "1 33 33"
    names = {a.get("Name") for a in root.iter("Attribute")}
    assert {"V", "displacement_0", "det_1"} <= names
    summary = json.loads((outdir / "summary.json").read_text())
    assert summary["complete"] and summary["ranks"] == 2
    assert [lv["level"] for lv in summary["levels"]] == [4, 5]
    assert summary["petsc_version"].count(".") == 2
    assert len(summary["history"]) == sum(lv["alternations"] for lv in summary["levels"])


def test_same_result_on_1_and_2_ranks(small_runs):
    (out1, _), (out2, _) = small_runs[1], small_runs[2]
    s1 = json.loads((out1 / "summary.json").read_text())
    s2 = json.loads((out2 / "summary.json").read_text())
    e1, e2 = s1["history"][-1]["energy"], s2["history"][-1]["energy"]
    assert abs(e1 - e2) <= 1e-6 * abs(e1), (e1, e2)
    with h5py.File(out1 / "average.h5", "r") as f1, h5py.File(out2 / "average.h5", "r") as f2:
        assert np.allclose(f1["V"][...], f2["V"][...], atol=1e-6)


@pytest.mark.slow
def test_bars_bend_angle_like_the_paper(tmp_path):
    """Figure 2.4: the average of a straight and a 118 degree bar bends by about 150 degrees."""
    outdir = tmp_path / "bars"
    result = run_cli(["-outdir", str(outdir), "-level", "7", "-figures", "0"], ranks=2)
    assert result.returncode == 0, result.stderr
    angle_straight = bend_angle(str(outdir / "average.h5"), "bar:180", 0)
    angle_folded = bend_angle(str(outdir / "average.h5"), "bar:118", 1)
    assert 140 <= angle_straight <= 160, angle_straight
    # both inputs are mapped onto the same average
    assert abs(angle_straight - angle_folded) < 5, (angle_straight, angle_folded)


def _png(path, array):
    from PIL import Image

    Image.fromarray(np.asarray(array, dtype=np.uint8)).save(path)
    return str(path)


@pytest.mark.parametrize("ranks", [1, 2])
def test_bad_input_files(tmp_path, ranks):
    disc = np.zeros((64, 64))
    yy, xx = np.mgrid[:64, :64]
    disc[(yy - 32) ** 2 + (xx - 30) ** 2 < 15**2] = 255
    good = _png(tmp_path / "disc.png", disc)
    cases = {
        "empty": ([_png(tmp_path / "black.png", np.zeros((64, 64))), good], "black.png"),
        "full": ([_png(tmp_path / "white.png", np.full((64, 64), 255)), good], "white.png"),
        "missing": ([str(tmp_path / "nothere.png"), good], "nothere.png"),
        "format": ([str(tmp_path / "shape.xyz"), good], "shape.xyz"),
        "mixed": ([good, str(tmp_path / "vol.npy")], "vol.npy"),
    }
    (tmp_path / "shape.xyz").write_text("1 2 3\n")
    np.save(tmp_path / "vol.npy", np.pad(np.ones((6, 6, 6)), 4))
    for name, (files, culprit) in cases.items():
        out = tmp_path / f"out-{name}"
        result = run_cli([*files, "-outdir", str(out), "-level", "5"], ranks=ranks, timeout=120)
        lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: error:")]
        assert result.returncode == 2, (name, result.stderr)
        assert len(lines) == ranks and all(culprit in ln for ln in lines), (name, lines)
        assert "Traceback" not in result.stderr
        assert not out.exists() or not (out / "summary.json").exists()
        assert not out.exists() or leftover_partials(out) == []


def test_monitor_time_series(tmp_path):
    """-monitor_output N: a snapshot every N alternations, played by ParaView as a series."""
    out = tmp_path / "mon"
    result = run_cli(["-outdir", str(out), "-level", "5", "-max_it", "4", "-monitor_output", "2",
                      "-figures", "0"], ranks=2)
    assert result.returncode == 0, result.stderr
    assert leftover_partials(out) == []
    root = ET.parse(out / "monitor.xdmf").getroot()
    series = root.find(".//Grid[@CollectionType='Temporal']")
    steps = series.findall("Grid")
    assert len(steps) == 4  # levels 4 and 5, 4 alternations each, every 2nd
    assert [float(g.find("Time").get("Value")) for g in steps] == [0, 1, 2, 3]
    for k, grid in enumerate(steps):
        ref = grid.find(".//Attribute[@Name='V']/DataItem").text.split(":")[0]
        assert ref == f"monitor/step_{k:04d}.h5"
        with h5py.File(out / ref, "r") as f:
            assert f.attrs["step"] == k and f["V"].shape[0] == (17 if k < 2 else 33)


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPTIONS_FILES = sorted(glob.glob(os.path.join(REPO, "inputs", "*.opts")))


def read_options_file(path: str) -> dict:
    """The options of an options file: name -> value (text), comments and blank lines left out."""
    out = {}
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.split("#", 1)[0].strip()
            if line:
                name, _, value = line.partition(" ")
                out[name.lstrip("-")] = value.strip()
    return out


def _as_parameter(text: str, like):
    """An option's text as a value of the type of ``like`` (a value of summary.json)."""
    if isinstance(like, bool):
        return text.lower() not in ("0", "false", "no", "off")
    if isinstance(like, int):
        return int(float(text))
    return type(like)(text)


def test_there_are_options_files():
    assert len(OPTIONS_FILES) >= 5, OPTIONS_FILES


@pytest.mark.parametrize("path", OPTIONS_FILES, ids=os.path.basename)
def test_options_file_runs(tmp_path, path):
    """Every options file of inputs/ runs at a small level: options given after
    -options_file win over the file's (PETSc reads the command line in order), the file's
    other options reach the run's parameters, and the run writes a complete summary."""
    given = read_options_file(path)
    three_d = "cylinder" in given.get("shapes", "")
    small = {"level": "4" if three_d else "5", "coarse_level": "3" if three_d else "4",
             "max_it": "3", "figures": "0"}
    outdir = tmp_path / "out"
    args = ["-options_file", path]
    for name, value in small.items():
        args += [f"-{name}", value]
    result = run_cli([*args, "-outdir", str(outdir)], timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    summary = json.loads((outdir / "summary.json").read_text())
    assert summary["complete"]
    assert summary["case"] == given.get("case", os.path.splitext(os.path.basename(path))[0])
    assert [lv["level"] for lv in summary["levels"]] == list(
        range(int(small["coarse_level"]), int(small["level"]) + 1))
    params = summary["parameters"]
    for name, text in {**given, **small}.items():
        assert params[name] == _as_parameter(text, params[name]), (name, params[name], text)
    assert leftover_partials(outdir) == []
