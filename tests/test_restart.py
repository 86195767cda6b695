"""Checkpoints after every level and every -checkpoint_every alternations, a clean stop on
SIGTERM, and the exact restart."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time

import shutil

import h5py
import numpy as np
import pytest

from problems import cli_command, run_cli

# a strict -gtol keeps level 6 going for -max_it alternations (it converges in about 20 at
# the default), long enough to be cut in; a renewal period of the tangent model that is
# not a divisor of the checkpoint period, so that a restart must renew it where the
# uninterrupted run did (after the checkpoint) to be exact
RUN = ["-level", "6", "-coarse_level", "5", "-figures", "0", "-gtol", "1e-4", "-max_it", "60",
       "-h0_renew", "3"]
FIELDS = ("V", "displacement_0", "displacement_1")


def _fields(out):
    with h5py.File(out / "average.h5", "r") as f:
        return {k: f[k][()] for k in FIELDS}


def _energies(out):
    with open(out / "summary.json", encoding="utf-8") as f:
        return [h["energy"] for h in json.load(f)["history"]]


def _newest_checkpoint(out):
    try:
        with open(out / "checkpoint.json", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):  # not written yet (it is replaced atomically)
        return None


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat", encoding="utf-8") as f:
                    stat = f.read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _interrupt(out, ranks: int, ready, extra=()):
    """Start a run and SIGTERM it once ``ready(checkpoint)`` holds for its newest checkpoint
    (the file, not the launcher's late forwarded lines, tells where the run is); its
    return code and stderr.  The signal goes to the ranks themselves, as a batch system
    sends it to every task: mpirun forwards a signal of its own to the ranks about a second
    late (measured: 39 alternations of the 65^2 level), long enough to finish the level."""
    cmd, env = cli_command([*RUN, *extra, "-outdir", str(out)], ranks)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=env)
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        state = _newest_checkpoint(out)
        if state is not None and ready(state):
            # mpirun's children are the ranks; a singleton's child is Open MPI's daemon
            for pid in _children(proc.pid) if ranks > 1 else [proc.pid]:
                os.kill(pid, signal.SIGTERM)
            break
        time.sleep(0.02)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


# SIGTERM once level 5 is saved (the newest checkpoint is then level 5 or level 6 at
# alternation 20), or once level 6 has its first checkpoint with -checkpoint_every 10 (the
# newest then is a multiple of 10 within level 6)
CUTS = {
    "level": (lambda c: c.get("level") == 5 and "mid" not in c, [],
              r"(levels up to 5|level 6 up to alternation 20) saved",
              r"restart: (levels 5\.\.5|level 6 from alternation 20)"),
    "mid": (lambda c: (c.get("mid") or {}).get("level") == 6, ["-checkpoint_every", "10"],
            r"level 6 up to alternation \d*0 saved", r"restart: level 6 from alternation \d*0"),
}


@pytest.mark.parametrize("ranks, where", [(1, "level"), (1, "mid"), (2, "mid")])
def test_sigterm_then_restart_gives_the_uninterrupted_result(tmp_path, ranks, where):
    """Bitwise the fields and energies of an uninterrupted run on the same number of ranks;
    on the other number of ranks, to roundoff."""
    ready, extra, saved, resumed = CUTS[where]
    run = [*RUN, *extra]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    result = run_cli([*run, "-outdir", str(whole)], ranks=ranks, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "L6 it  40" in result.stdout  # the level is long enough to be cut in it

    rc, err = _interrupt(cut, ranks, ready, extra)
    # every rank exits with 128 + 15; mpirun, signalled itself, returns its own non-zero code
    assert rc == 128 + signal.SIGTERM if ranks == 1 else rc != 0, (rc, err)
    lines = [ln for ln in err.splitlines() if ln.startswith("petscavg:")]
    assert len(lines) == 1 and "interrupted" in lines[0], err
    assert re.search(saved + f" in {re.escape(str(cut))}", lines[0]), lines[0]
    assert "-restart" in lines[0] and "Traceback" not in err
    assert not (cut / "summary.json").exists() and not (cut / "average.h5").exists()
    assert (cut / "checkpoint_fields.h5").exists() == ("up to alternation" in lines[0])
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(cut, elsewhere)

    # another parameter set is refused; then the same command with -restart finishes
    other = run_cli([*run, "-gamma", "2e7", "-restart", str(cut)], ranks=ranks, timeout=300)
    assert other.returncode == 2 and "checkpoint is of another case" in other.stderr
    again = run_cli([*run, "-restart", str(cut)], ranks=ranks, timeout=600)
    assert again.returncode == 0, again.stderr
    assert re.search(resumed, again.stdout), again.stdout
    assert not (cut / "checkpoint_fields.h5").exists()  # superseded by the level's file

    a, b = _fields(whole), _fields(cut)
    for key in FIELDS:
        assert np.array_equal(a[key], b[key]), key  # bitwise
    assert _energies(whole) == _energies(cut)

    moved = run_cli([*run, "-restart", str(elsewhere)], ranks=3 - ranks, timeout=600)
    assert moved.returncode == 0, moved.stderr
    # roundoff of the other partition, grown over a level that creeps along a flat valley
    # at -max_it: the fields move apart (measured 3e-3 in V), the energy does not
    e_whole, e_moved = _energies(whole)[-1], _energies(elsewhere)[-1]
    assert abs(e_moved - e_whole) <= 1e-6 * abs(e_whole), (e_whole, e_moved)


def test_restart_without_a_checkpoint_is_one_line(tmp_path):
    result = run_cli([*RUN, "-restart", str(tmp_path)], timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("petscavg: error:") == 1 and "no checkpoint" in result.stderr
