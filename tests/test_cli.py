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
    (["-level", "3", "-coarse_level", "4"], "below -coarse_level"),
    (["-level", "1"], "-level 1: must be at least 2"),
    (["-level", "five"], "expected an integer"),
    (["-shapes", "bar:abc"], "angle must be a number"),
    (["-shapes", "blob:3"], "no such file"),
    (["-descent", "newton"], "-descent newton"),
    (["-h0", "trce"], "-h0 trce: expected auto, tangent, trace"),
    # a misspelt options file: PETSc's initialisation would stop on it with a traceback
    (["-options_file", "inputs/kidneys3d.op"], "-options_file inputs/kidneys3d.op: no such file"),
    (["-options_file", "."], "-options_file .: a directory"),
    # a solver option PETSc refuses when it sets the solver up: its message, no traceback
    (["-riesz_mg_levels_ksp_type", "chebyshev", "-riesz_mg_levels_ksp_chebyshev_esteig_noisy",
      "0"], "-riesz_ solver cannot be set up with these options: Chebyshev must use a noisy"),
    # ... and one whose operator exists only at its first solve (the v-step's)
    (["-v_pc_type", "lu", "-v_pc_factor_mat_solver_type", "nosuch"],
     "-v_ solver cannot be set up with these options: Could not locate solver type nosuch"),
])
def test_bad_input_one_line_per_run(tmp_path, ranks, args, message):
    result = run_cli(["-outdir", str(tmp_path / "out"), *args], ranks=ranks, timeout=120)
    assert result.returncode == 2
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: error:")]
    assert len(lines) == 1, result.stderr  # rank 0 only
    assert result.stderr.count("petscavg: warning:") <= 1, result.stderr
    assert all(message in ln for ln in lines), lines
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "summary.json").exists()


def test_help():
    result = run_cli(["-help"])
    assert result.returncode == 0
    assert "-coarse_level" in result.stdout and "average.xdmf" in result.stdout


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory):
    """The default bars at 33^2 on 1 and 2 ranks (the initial Hessian of 3D)."""
    out = {}
    for ranks in (1, 2):
        outdir = tmp_path_factory.mktemp(f"bars{ranks}")
        # -h0 elastic: with the default tangent model the two converged runs end 2e-4 apart
        # in energy (README, known limitations)
        result = run_cli(["-outdir", str(outdir), *SMALL, "-h0", "elastic"], ranks=ranks)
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
        "nan": ([str(tmp_path / "nan.npy")] * 2, "nan.npy: 1 of 2744 values are not finite"),
        "pickled": ([str(tmp_path / "objects.npy")] * 2, "objects.npy: holds pickled"),
    }
    nan = np.pad(np.ones((6, 6, 6)), 4)
    nan[0, 0, 0] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    np.save(tmp_path / "objects.npy", np.array([{}, None]), allow_pickle=True)
    (tmp_path / "shape.xyz").write_text("1 2 3\n")
    np.save(tmp_path / "vol.npy", np.pad(np.ones((6, 6, 6)), 4))
    for name, (files, culprit) in cases.items():
        out = tmp_path / f"out-{name}"
        result = run_cli([*files, "-outdir", str(out), "-level", "5"], ranks=ranks, timeout=120)
        lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: error:")]
        assert result.returncode == 2, (name, result.stderr)
        assert len(lines) == 1 and culprit in lines[0], (name, lines)
        assert "Traceback" not in result.stderr
        assert not out.exists() or not (out / "summary.json").exists()
        assert not out.exists() or leftover_partials(out) == []


def test_monitor_time_series(tmp_path):
    """-monitor_output N: a snapshot every N alternations, played by ParaView as a series."""
    out = tmp_path / "mon"
    result = run_cli(["-outdir", str(out), "-level", "5", "-coarse_level", "4", "-max_it", "4",
                      "-monitor_output", "2", "-figures", "0"], ranks=2)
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


# ---------------------------------------------------------------------------------------------
# Runs a user can trust: every argument heard, the output folder checked first and never
# stale, the memory known before it is used, one error line per run

TINY = ["-level", "4", "-coarse_level", "4", "-max_it", "2", "-figures", "0"]


def _error_lines(result) -> list:
    return [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: error:")]


def _refused(result, *words) -> str:
    """The one error line of a refused run, which holds every one of ``words``."""
    lines = _error_lines(result)
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    assert all(w in lines[0] for w in words), lines[0]
    return lines[0]


@pytest.mark.parametrize("argv, files, petsc, problems", [
    (["-level", "5", "a.png", "b.png"], ["a.png", "b.png"], ["-level", "5"], []),
    (["a.png", "-level", "5", "b.png"], ["a.png", "b.png"], ["-level", "5"], []),
    # a flag takes a truth value only; then the next argument is an input
    (["-grey", "a.png", "b.png"], ["a.png", "b.png"], ["-grey"], []),
    (["-figures", "0", "a.png"], ["a.png"], ["-figures", "0"], []),
    (["-bench", "yes", "a.png"], ["a.png"], ["-bench", "yes"], []),
    # an option of the table with a value takes it whatever it looks like (numbers too)
    (["-grey_threshold", "-1", "a.png"], ["a.png"], ["-grey_threshold", "-1"], []),
    (["-outdir", "x.png", "a.png"], ["a.png"], ["-outdir", "x.png"], []),
    (["-shapes", "a.png,b.png"], [], ["-shapes", "a.png,b.png"], []),
    # PETSc's options take one value unless it looks like an input
    (["-log_view", "a.png"], ["a.png"], ["-log_view"], []),
    (["-log_view", "ascii:prof.txt", "a.png"], ["a.png"], ["-log_view", "ascii:prof.txt"], []),
    (["-phi_tao_type", "bncg", "a.stl"], ["a.stl"], ["-phi_tao_type", "bncg"], []),
    (["-v_ksp_rtol", "-1e-3", "x.nii.gz"], ["x.nii.gz"], ["-v_ksp_rtol", "-1e-3"], []),
    (["-phi_tao_monitor", "bar:90"], ["bar:90"], ["-phi_tao_monitor"], []),
    (["-options_file", "run.txt", "list.txt"], ["list.txt"], ["-options_file", "run.txt"], []),
    (["--level", "5", "a.png"], ["a.png"], ["--level", "5"], []),
    # a missing value is a mistake, found before PETSc takes the next option as one
    (["a.png", "-level"], ["a.png"], ["-level"], ["-level: needs a value"]),
    (["-level", "-gamma", "1"], [], ["-level", "-gamma", "1"], ["-level: needs a value"]),
])
def test_split_argv(argv, files, petsc, problems):
    from petscavg.__main__ import split_argv

    line = split_argv(["petscavg", *argv])
    assert line.files == files
    assert line.petsc_argv == ["petscavg", *petsc]
    assert line.problems == problems


def test_the_table_is_read_before_petsc_starts():
    """__main__ splits the command line with the options table before PETSc is initialised:
    importing petscavg.options must not import petsc4py.PETSc."""
    import subprocess
    import sys

    code = ("import sys; import petscavg.__main__, petscavg.options; "
            "print('petsc4py.PETSc' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_option_names_checked():
    from petscavg.optionnames import check_option_names

    known = ["level", "outdir", "overwrite", "quiet", "memory_check", "log_view",
             "malloc_debug", "options_file", "options_left", "viewer_binary_skip_info"]
    assert check_option_names(known) == ([], [])
    errors, _ = check_option_names(["levle", "gama", "zzzzzz"])
    assert errors[0].startswith("-gama (did you mean -gamma")
    assert errors[1].startswith("-levle (did you mean -level")
    assert errors[2] == "-zzzzzz"
    listed = ["phi_tao_monitor", "phi_tao_type", "v_ksp_type", "riesz_mg_levels_1_ksp_type"]
    errors, unverified = check_option_names(
        ["phi_tao_monitr", "v_ksp_converged_reason", "phi_tao_view", "riesz_mg_levels_7_ksp_type",
         "riesz_mg_levels_ksp_type", "phi_tao_bnk_max_cg_its", "ksp_monitor"], listed)
    assert errors[0].startswith("-ksp_monitor (did you mean -phi_tao_monitor")  # unprefixed
    assert errors[1:] == ["-phi_tao_monitr (did you mean -phi_tao_monitor?)"]
    assert unverified == ["phi_tao_bnk_max_cg_its"]  # nothing like it listed: asked at the end


def test_solver_options_listed_silently():
    """The solvers' options are read from PETSc's -help text, captured, not printed.  In a
    process of its own, as in a run (the check comes before any solver exists): PETSc prints
    the help of an options prefix and title only once per process, and a solver of the same
    prefix made earlier (by another test) would take those lines out of the text."""
    import subprocess
    import sys

    code = ("import json; from petsc4py import PETSc; "
            "from petscavg.cli import solver_option_names; "
            "print(json.dumps(solver_option_names(PETSc.COMM_WORLD)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    names = set(json.loads(out.stdout))  # one line of JSON: nothing else was printed
    for name in ("v_ksp_type", "v_ksp_rtol", "seg_ksp_max_it", "phi_tao_monitor",
                 "phi_tao_ls_type", "phi_tao_lmvm_recycle", "riesz_pc_mg_galerkin",
                 "riesz_mg_levels_1_ksp_type", "riesz_mg_coarse_ksp_type"):
        assert name in names, name


def test_never_used_asks_petsc():
    from petsc4py import PETSc

    from petscavg.cli import never_used

    opts = PETSc.Options()
    opts.setValue("phi_test_never_read", "1")
    opts.setValue("phi_test_read", "2")
    opts.getString("phi_test_read")
    assert never_used(["phi_test_never_read", "phi_test_read"]) == ["phi_test_never_read"]


@pytest.mark.parametrize("ranks", [1, 2])
@pytest.mark.parametrize("args, words", [
    (["-levle", "5"], ["unknown option -levle", "did you mean -level"]),
    (["-phi_tao_monitr"], ["unknown option -phi_tao_monitr", "did you mean -phi_tao_monitor"]),
    (["-ksp_monitor"], ["unknown option -ksp_monitor", "-v_ksp_monitor"]),
    (["-level"], ["-level: needs a value"]),
])
def test_unknown_option_refused_before_any_work(tmp_path, ranks, args, words):
    out = tmp_path / "out"
    result = run_cli([*args, "-outdir", str(out)], ranks=ranks, timeout=120)
    _refused(result, *words)
    assert not out.exists()  # before the output folder, the inputs and the solvers


@pytest.fixture(scope="module")
def quiet_run(tmp_path_factory):
    """Inputs after and between the options, -quiet, a solver option that nothing reads."""
    folder = tmp_path_factory.mktemp("quiet")
    disc = np.zeros((48, 48))
    yy, xx = np.mgrid[:48, :48]
    disc[(yy - 24) ** 2 + (xx - 20) ** 2 < 12**2] = 255
    bar = np.zeros((48, 48))
    bar[14:34, 8:40] = 255
    a, b = _png(folder / "a.png", disc), _png(folder / "b.png", bar)
    out = folder / "out"
    result = run_cli([*TINY, a, "-outdir", str(out), b, "-quiet", "-v_unheard_of", "1"])
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result, (a, b)


def test_inputs_after_the_options(quiet_run):
    out, _, files = quiet_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parameters"]["shapes"] == ",".join(files)
    with h5py.File(out / "average.h5", "r") as f:
        assert [f.attrs[f"source_{i}"] for i in (0, 1)] == [os.path.abspath(p) for p in files]


def test_quiet_terminal_full_log(quiet_run):
    out, result, _ = quiet_run
    said = result.stdout.splitlines()
    assert said[-1].startswith("done in"), said
    assert not any(ln.startswith(("L4 it", "memory:", "level 4")) for ln in said), said
    log = (out / "petscavg.log").read_text()
    for line in ("memory: about", "a.png: 2D raster", "L4 it   1", "level 4 (17^2)", "done in"):
        assert line in log, line


def test_unheard_solver_option_warned(quiet_run):
    _, result, _ = quiet_run
    assert "no solver read the option -v_unheard_of" in result.stdout + result.stderr


def test_lmvm_matrix_options_under_the_descent_prefix(tmp_path):
    """-phi_tao_lmvm_mat_* reach the LMVM matrix (PETSc 3.18 reads those options without
    the TAO's prefix): the history size changes the descent and is not reported unread;
    a misspelt one is."""
    run = ["-level", "4", "-coarse_level", "4", "-max_it", "12", "-figures", "0"]

    def energies(extra, name):
        result = run_cli([*run, *extra, "-outdir", str(tmp_path / name)])
        assert result.returncode == 0, result.stderr[-3000:]
        history = json.loads((tmp_path / name / "summary.json").read_text())["history"]
        return [h["energy"] for h in history], result.stdout + result.stderr

    default, _ = energies([], "default")
    short, said = energies(["-phi_tao_lmvm_mat_lmvm_hist_size", "1"], "short")
    assert short != default
    assert "no solver read" not in said
    _, said = energies(["-phi_tao_lmvm_mat_lmvm_hist_sze", "1"], "typo")
    assert "no solver read the option -phi_tao_lmvm_mat_lmvm_hist_sze" in said


# ---------------------------------------------------------------------------------------------
# The output folder


@pytest.mark.parametrize("ranks", [1, 2])
def test_outdir_that_is_a_file(tmp_path, ranks):
    plain = tmp_path / "passwd"
    plain.write_text("root:x:0:0\n")
    result = run_cli(["-outdir", str(plain), *TINY], ranks=ranks, timeout=120)
    _refused(result, f"-outdir {plain}", "not a folder")
    assert plain.read_text() == "root:x:0:0\n"


@pytest.mark.parametrize("ranks", [1, 2])
def test_outdir_not_writable(tmp_path, ranks):
    if os.geteuid() == 0:  # root writes anywhere on a normal file system
        place = "/proc/petscavg-test/out"
    else:
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o555)
        place = str(tmp_path / "ro" / "out")
    result = run_cli(["-outdir", place, *TINY], ranks=ranks, timeout=120)
    _refused(result, f"-outdir {place}", "cannot write there")


def _earlier_run(tmp_path, small_runs):
    """A copy of a complete run, with files of the kinds a run writes that this one did not
    (more pages, a monitor series, resampled inputs) and a file of the user's."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(small_runs[1][0], old)
    (old / "monitor").mkdir()
    for name in ("deformations_3.png", "monitor/step_0007.h5", "input_frame_5.h5",
                 "average_surface.stl", ".partial-average.h5", "notes.txt"):
        (old / name).write_text("stale")
    return old


def test_outdir_of_an_earlier_run_refused(tmp_path, small_runs):
    old = _earlier_run(tmp_path, small_runs)
    before = sorted(str(p) for p in old.rglob("*"))
    summary = (old / "summary.json").read_text()
    result = run_cli(["-outdir", str(old), *TINY], timeout=120)
    _refused(result, f"-outdir {old}", "a complete run of case 'bars2d', level 5", "-overwrite")
    assert sorted(str(p) for p in old.rglob("*")) == before
    assert (old / "summary.json").read_text() == summary


def test_overwrite_removes_the_earlier_run(tmp_path, small_runs):
    old = _earlier_run(tmp_path, small_runs)
    result = run_cli(["-outdir", str(old), *TINY, "-overwrite"], ranks=2, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    names = sorted(p.name for p in old.iterdir())
    assert names == ["average.h5", "average.xdmf", "average_level4.h5", "average_level4.xdmf",
                     "checkpoint.json", "notes.txt", "petscavg.log", "summary.json"], names
    summary = json.loads((old / "summary.json").read_text())
    assert summary["complete"] and summary["parameters"]["level"] == 4
    assert "files of an earlier run" in (old / "petscavg.log").read_text()


def test_failed_run_leaves_no_complete_summary(tmp_path, small_runs):
    """A run that fails in the solver after -overwrite removed the earlier run: no
    summary.json at all (complete or not), no results of the earlier run beside its log."""
    old = _earlier_run(tmp_path, small_runs)
    result = run_cli(["-outdir", str(old), *TINY, "-overwrite", "-v_ksp_max_it", "1"],
                     timeout=120)
    assert result.returncode == 3, result.stderr[-3000:]
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("petscavg: ")]
    assert len(lines) == 1 and lines[0].startswith("petscavg: solver failure:"), lines
    assert "Traceback" not in result.stderr
    assert sorted(p.name for p in old.iterdir()) == ["notes.txt", "petscavg.log"]
    assert lines[0] in (old / "petscavg.log").read_text()


def test_a_failed_runs_log_does_not_block_the_next(tmp_path):
    out = tmp_path / "out"
    damaged = tmp_path / "damaged.png"
    damaged.write_bytes(b"not an image at all")
    for _ in range(2):  # the second run is refused for its input, not for the folder
        result = run_cli([str(damaged), str(damaged), "-outdir", str(out), *TINY],
                         timeout=120)
        line = _refused(result, f"{damaged}: not a readable image")
        assert sorted(p.name for p in out.iterdir()) == ["petscavg.log"]
        assert line in (out / "petscavg.log").read_text()


def test_a_missing_input_is_refused_before_the_output_folder_exists(tmp_path):
    out = tmp_path / "out"
    there = tmp_path / "there.png"
    there.write_bytes(b"\x89PNG")  # exists: the missing one is refused first
    missing = str(tmp_path / "missing.png")
    result = run_cli([str(there), missing, "-outdir", str(out), *TINY], timeout=120)
    _refused(result, f"{missing}: no such file")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# Memory


def test_memory_estimate_reproduces_the_calibration():
    """Measured peak RSS (MB, largest rank) of the calibration runs; the estimate lies above
    each, by less than a quarter."""
    from petscavg.inputs.memory import estimate_mb

    # (dim, level, ranks, shapes): MB; 3D: KiTS19 kidneys (petscavg/inputs/memory.py), with
    # the V-cycles' rows and the shared scratch matrix, except 3 kidneys on 2 and 4 ranks
    # (with the rows alone: more than they take now)
    measured = {(2, 7, 1, 2): 296, (2, 8, 1, 2): 482, (2, 8, 2, 2): 396, (2, 9, 1, 2): 1193,
                (2, 7, 1, 4): 333,
                (3, 6, 1, 1): 953, (3, 6, 1, 3): 1384, (3, 6, 1, 5): 1809,
                (3, 6, 2, 1): 635, (3, 6, 2, 3): 911, (3, 6, 2, 5): 1089, (3, 6, 4, 3): 598,
                (3, 5, 1, 5): 465, (3, 7, 2, 5): 6767}
    for (dim, level, ranks, shapes), mb in measured.items():  # all with -descent lmvm
        estimate = estimate_mb(level, dim, shapes, ranks, descent="lmvm")
        assert mb <= estimate <= 1.25 * mb, (dim, level, ranks, shapes, estimate, mb)
    # three generated cylinders: 1374 MB at 65^3 on 1 rank, 5409 at 129^3 on 2 (with the
    # rows alone)
    assert 1374 <= estimate_mb(6, 3, 3, 1, descent="lmvm") <= 1.25 * 1374
    assert 5409 <= estimate_mb(7, 3, 3, 2, descent="lmvm") <= 1.25 * 5409
    # the tangent model: two kidneys on 2 ranks, 505 MB at 33^3 and 2301 at 65^3
    assert 505 <= estimate_mb(5, 3, 2, 2, tangent=True, descent="lmvm") <= 1.25 * 505
    assert 2301 <= estimate_mb(6, 3, 2, 2, tangent=True, descent="lmvm") <= 1.25 * 2301
    # the default -descent lbfgs: 5 kidneys on 2 ranks, 821 MB at 65^3, 4503 at 129^3
    for level, mb in ((6, 821), (7, 4503)):
        assert mb <= estimate_mb(level, 3, 5, 2) <= 1.25 * mb, (level, estimate_mb(level, 3, 5, 2))
    assert estimate_mb(8, 2, 4, 1) > estimate_mb(8, 2, 2, 1) > estimate_mb(8, 2, 2, 2)


def test_memory_available_is_read():
    from petscavg.inputs.memory import available_mb

    available = available_mb()
    assert available is None or 0 < available < 2**40


def test_memory_check_can_be_skipped(comm):
    from petscavg.cli import check_memory
    from petscavg.errors import UserError
    from petscavg.options import Parameters

    mpi = comm.tompi4py()
    with pytest.raises(UserError, match="-level 15: the run needs about .* GB .*-memory_check 0"):
        check_memory(Parameters(level=15), 2, 2, mpi)
    check_memory(Parameters(level=15, memory_check=False), 2, 2, mpi)  # only logged


@pytest.mark.parametrize("ranks", [1, 2])
def test_level_14_refused_before_any_work(tmp_path, ranks):
    out = tmp_path / "out"
    result = run_cli(["-level", "14", "-outdir", str(out)], ranks=ranks, timeout=120)
    _refused(result, "-level 14: the run needs about", "GB", "-memory_check 0")
    assert not out.exists()


def test_level_by_dimension():
    """-level 0 (the default) is 8 in 2D and 6 in 3D, never below -coarse_level; a given
    -level stays.  -coarse_level 0 (the default) is 5 in 2D and 4 in 3D, never above the
    finest level; a given -coarse_level stays."""
    from petscavg.options import Parameters

    for dim, coarse, want in ((2, 4, 8), (3, 4, 6), (3, 7, 7)):
        params = Parameters(coarse_level=coarse)
        params.validate()
        params.resolve_level(dim)
        assert params.level == want
    params = Parameters(level=5, coarse_level=3)
    params.resolve_level(3)
    assert params.level == 5
    for dim, level, want in ((2, 0, (8, 5)), (3, 0, (6, 4)), (2, 4, (4, 4)), (3, 3, (3, 3)),
                             (3, 7, (7, 4))):
        params = Parameters(level=level)
        params.validate()
        params.resolve_level(dim)
        assert (params.level, params.coarse_level) == want


def test_h5py_without_mpi_serves_one_rank_and_refuses_more(monkeypatch, tmp_path):
    """An h5py built without MPI (PyPI's): one rank writes with h5py's default driver; on
    more ranks the run is refused at once, in one line, before any level is computed."""
    import types

    from petscavg.errors import UserError
    from petscavg.output import fields

    serial = types.SimpleNamespace(get_config=lambda: types.SimpleNamespace(mpi=False),
                                   File=fields.h5py.File)
    monkeypatch.setattr(fields, "h5py", serial)
    fields.check_parallel_hdf5(1)
    with fields.open_h5(str(tmp_path / "one.h5"), "w", types.SimpleNamespace(size=1)) as f:
        f["x"] = np.arange(3.0)
    with pytest.raises(UserError, match="built without MPI, so 2 ranks cannot write"):
        fields.check_parallel_hdf5(2)
    with pytest.raises(UserError, match="built without MPI"):
        fields.open_h5(str(tmp_path / "two.h5"), "w", types.SimpleNamespace(size=2))
    assert not (tmp_path / "two.h5").exists()
