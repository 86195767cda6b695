"""The hardware figures of the performance report (FMA peak, triad, the kernel's roofline)
and the report's keys in summary.json after a tiny run."""

import json
import math
import time
from types import SimpleNamespace

import pytest
from numba import njit

from problems import run_cli

from petscavg.output import performance as perf


@njit(cache=True)
def _dependent_chain(x, a, b, n):
    """n times x <- x a + b: each step waits for the one before (no vectors, no FMA)."""
    for _ in range(n):
        x = x * a + b
    return x


def scalar_chain_gflops(n: int = 20_000_000) -> float:
    """Rate (GFLOP/s, 2 flops a step) of one dependent scalar multiply-add chain."""
    _dependent_chain(1.0, 0.5, 0.5, 10)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        _dependent_chain(1.0, 1.0 - 1e-9, 1e-9, n)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n / best / 1e9


def test_fma_peak_above_a_scalar_chain():
    peak = perf.fma_peak(flops=5e8, repeats=3)
    assert math.isfinite(peak) and peak > 0.0
    # vectors and independent chains: far above one dependent scalar chain
    assert peak > 2.0 * scalar_chain_gflops()


def test_cpu_flags_read_from_cpuinfo(tmp_path):
    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx fma avx2 bmi2\n\n"
                    "processor\t: 1\nflags\t\t: fpu sse2\n")
    assert perf.cpu_simd_flags(str(fake)) == ["sse2", "avx", "fma", "avx2"]
    assert perf.cpu_simd_flags(str(tmp_path / "missing")) == []
    assert set(perf.cpu_simd_flags()) <= set(perf.SIMD_FLAGS)


def test_roofline_bound_is_the_larger_fraction():
    # 1e9 flops and 1e8 bytes in 1 s against 10 GFLOP/s and 1 GB/s: intensity 10 = balance
    even = perf.roofline(1e9, 1e8, 1.0, 10.0, 1.0)
    assert even["fraction_of_peak"] == pytest.approx(0.1)
    assert even["fraction_of_triad"] == pytest.approx(0.1)
    flop = perf.roofline(1e9, 1e7, 1.0, 10.0, 1.0)  # intensity 100 > balance 10
    assert flop["bound"] == "flop" and flop["fraction_of_bound"] == pytest.approx(0.1)
    memory = perf.roofline(1e9, 1e9, 1.0, 10.0, 1.0)  # intensity 1 < balance 10
    assert memory["bound"] == "memory" and memory["fraction_of_bound"] == pytest.approx(1.0)


def test_flop_counts_only_for_the_counted_material():
    default = SimpleNamespace(p=4.0, q=4.0, r=2.0, s=2.0, a2=0.0, composition="q1")
    assert perf.kernel_flops_per_point(3, default) == 724
    assert perf.kernel_flops_per_point(3, default, gradient=False) == 497
    assert perf.kernel_flops_per_point(2, default) == 255
    assert perf.kernel_flops_per_point(3, SimpleNamespace(**{**vars(default), "a2": 1.0})) is None
    assert perf.kernel_flops_per_point(2, SimpleNamespace(**{**vars(default), "p": 6.0})) is None
    assert perf.kernel_flops_per_point(2, SimpleNamespace(**{**vars(default),
                                                             "composition": "c1"})) is None


def test_performance_section_of_a_tiny_3d_run(tmp_path):
    out = tmp_path / "out"
    result = run_cli(["-shapes", "cylinder:180,cylinder:120", "-level", "3", "-coarse_level", "3",
                      "-max_it", "2", "-figures", "0", "-bench", "1", "-outdir", str(out)],
                     timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    p = json.loads((out / "summary.json").read_text())["performance"]
    assert p["kernel_finest_level"] == 3
    assert p["kernel_flops_per_point"] == 724
    assert p["kernel_flops_per_point_energy_only"] < p["kernel_flops_per_point"]
    assert p["kernel_finest_bytes_per_point"] > 0 and p["kernel_finest_flop_per_byte"] > 0
    assert set(p["cpu_simd_flags"]) <= set(perf.SIMD_FLAGS)
    for key in ("fma_peak_gflop_per_s_per_rank", "triad_gb_per_s_per_rank",
                "kernel_finest_gflop_per_s_per_rank", "kernel_finest_gb_per_s_per_rank"):
        assert len(p[key]) == 1 and all(math.isfinite(v) and v > 0 for v in p[key]), key
    assert p["machine_balance_flop_per_byte"] > 0
    assert 0 < p["kernel_finest_fraction_of_peak"] < 1
    assert 0 < p["kernel_finest_fraction_of_triad"]
    assert p["kernel_bound"] in ("flop", "memory")
    assert p["kernel_fraction_of_bound"] == max(p["kernel_finest_fraction_of_peak"],
                                                p["kernel_finest_fraction_of_triad"])
