"""Checkpoints after every level and every -checkpoint_every alternations, a clean stop on
SIGTERM, and the exact restart."""

from __future__ import annotations

import json
import signal
import subprocess

import shutil

import h5py
import numpy as np
import pytest

from problems import cli_command, run_cli

RUN = ["-level", "6", "-coarse_level", "5", "-figures", "0"]
FIELDS = ("V", "displacement_0", "displacement_1")


def _fields(out):
    with h5py.File(out / "average.h5", "r") as f:
        return {k: f[k][()] for k in FIELDS}


def _energies(out):
    with open(out / "summary.json", encoding="utf-8") as f:
        return [h["energy"] for h in json.load(f)["history"]]


def _interrupt(out, ranks: int = 1, at: str = "L6 it   3"):
    """Start a run, SIGTERM it once the line starting with ``at`` is printed; its output."""
    cmd, env = cli_command([*RUN, "-outdir", str(out)], ranks)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith(at):
            proc.send_signal(signal.SIGTERM)
            break
    out_rest, err = proc.communicate(timeout=300)
    return proc.returncode, "".join(lines) + out_rest, err


# SIGTERM early in level 6 (the newest checkpoint: level 5 finished) or after its alternation
# 25 (the newest: level 6 at alternation 20, the default -checkpoint_every)
CUTS = {"level": ("L6 it   3", "levels up to 5 saved", "restart: levels 5..5"),
        "mid": ("L6 it  25", "level 6 up to alternation 20 saved",
                "restart: level 6 from alternation 20")}


@pytest.mark.parametrize("ranks, cut", [(1, "level"), (1, "mid"), (2, "mid")])
def test_sigterm_then_restart_gives_the_uninterrupted_result(tmp_path, ranks, cut):
    """Bitwise the fields and energies of an uninterrupted run on the same number of ranks;
    on the other number of ranks, to roundoff."""
    at, saved, resumed = CUTS[cut]
    whole, cutdir = tmp_path / "whole", tmp_path / "cut"
    result = run_cli([*RUN, "-outdir", str(whole)], ranks=ranks, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "L6 it  25" in result.stdout  # the level is long enough to be cut there

    rc, out, err = _interrupt(cutdir, ranks, at)
    # every rank exits with 128 + 15; mpirun, signalled itself, returns its own non-zero code
    assert rc == 128 + signal.SIGTERM if ranks == 1 else rc != 0, (rc, err)
    lines = [ln for ln in err.splitlines() if ln.startswith("petscavg:")]
    assert len(lines) == 1 and "interrupted" in lines[0], err
    assert f"{saved} in {cutdir}" in lines[0] and "-restart" in lines[0]
    assert "Traceback" not in err
    assert not (cutdir / "summary.json").exists() and not (cutdir / "average.h5").exists()
    assert (cutdir / "checkpoint_fields.h5").exists() == (cut == "mid")
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(cutdir, elsewhere)
    cut = cutdir

    # another parameter set is refused; then the same command with -restart finishes
    other = run_cli([*RUN, "-gamma", "2e7", "-restart", str(cut)], ranks=ranks, timeout=300)
    assert other.returncode == 2 and "checkpoint is of another case" in other.stderr
    again = run_cli([*RUN, "-restart", str(cut)], ranks=ranks, timeout=600)
    assert again.returncode == 0, again.stderr
    assert resumed in again.stdout
    assert not (cut / "checkpoint_fields.h5").exists()  # superseded by the level's file

    a, b = _fields(whole), _fields(cut)
    for key in FIELDS:
        assert np.array_equal(a[key], b[key]), key  # bitwise
    assert _energies(whole) == _energies(cut)

    moved = run_cli([*RUN, "-restart", str(elsewhere)], ranks=3 - ranks, timeout=600)
    assert moved.returncode == 0, moved.stderr
    c = _fields(elsewhere)
    for key in FIELDS:  # roundoff of the other partition, grown over a level (measured 2e-6)
        assert np.max(np.abs(a[key] - c[key])) < 1e-4, key


def test_restart_without_a_checkpoint_is_one_line(tmp_path):
    result = run_cli([*RUN, "-restart", str(tmp_path)], timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("petscavg: error:") == 1 and "no checkpoint" in result.stderr
