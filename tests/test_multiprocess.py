"""Several processes for real: jax.distributed with 2 processes on 127.0.0.1, 2 host devices each,
started and stopped by the test. simulate_batch and `viscoimpact simulate` must equal the
single-process results; a process killed mid-run must give a clear error in the other and leave no
output file."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import cli_in_process
from multiprocess_worker import N_SCENES, OUTPUTS, material, scenes

import viscoimpact_jax as vi

ROOT = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("multiprocess_worker.py")
TIMEOUT = 240  # seconds for a whole 2-process run, start to stop
ENV = dict(
    os.environ,
    XLA_FLAGS="--xla_force_host_platform_device_count=2",
    JAX_PLATFORMS="cpu",
    PYTHONPATH=str(ROOT),
    VISCOIMPACT_CACHE_DIR="off",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# one device per process, the default without XLA_FLAGS
ONE_DEVICE_ENV = {k: v for k, v in ENV.items() if k != "XLA_FLAGS"}


def _launch(commands, env=None):
    """Start one process per command (the same coordinator in each); Popen objects."""
    return [
        subprocess.Popen(
            c, cwd=ROOT, env=env or ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for c in commands
    ]


def _finish(procs, timeout=TIMEOUT):
    """Wait for every process within ``timeout`` seconds overall (killing all of them past it):
    [(returncode, stdout, stderr)]."""
    deadline, out = time.monotonic() + timeout, []
    try:
        for p in procs:
            so, se = p.communicate(timeout=max(deadline - time.monotonic(), 1))
            out.append((p.returncode, so, se))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


@pytest.mark.slow
def test_simulate_batch_over_two_processes_equals_one(tmp_path):
    coordinator = f"127.0.0.1:{_free_port()}"
    files = [tmp_path / f"p{i}.npz" for i in range(2)]
    runs = _finish(
        _launch(
            [
                [sys.executable, str(WORKER), coordinator, "2", str(i), str(files[i])]
                for i in range(2)
            ]
        )
    )
    for rc, so, se in runs:
        assert rc == 0, se[-3000:]
    reference = vi.simulate_batch(material(), vi.Scene(**scenes(N_SCENES)), outputs=OUTPUTS)
    # the deep rows are flagged
    assert not reference["valid"].all() and reference["valid"].mean() > 0.99
    for f in files:
        got = np.load(f)
        # one global mesh over both processes
        assert int(got["devices"]) == 4 and int(got["local_devices"]) == 2
        np.testing.assert_array_equal(got["status"], reference["status"])
        np.testing.assert_array_equal(got["valid"], reference["valid"])
        for k in OUTPUTS:
            np.testing.assert_allclose(got[k], reference[k], rtol=1e-13, atol=0, err_msg=k)


def _scenes_csv(path, n):
    s = scenes(n)
    pd.DataFrame(
        {
            "radius_m": s["radius"],
            "mass_kg": s["mass"],
            "v_normal_mps": s["v_normal"],
            "v_tangential_center_mps": s["v_tangential"],
            "spin_radps": s["spin"],
        }
    ).to_csv(path, index=False)


MATERIAL = (
    "E_storage=2e6,E_loss=4e5,G_storage=6.666666666666667e5,G_loss=1.3333333333333334e5,"
    "k_p=1.4142135623730951"
)


def _cli_commands(csv, out, coordinator, extra=(), quiet=(True, True)):
    return [
        [
            sys.executable,
            "-m",
            "fitting.cli",
            "simulate",
            str(csv),
            "--material",
            MATERIAL,
            "--out",
            str(out),
            "--outputs",
            ",".join(OUTPUTS),
            "--chunk-rows",
            "4000",
            *extra,
            *(["--quiet"] if quiet[i] else []),
            "--coordinator",
            coordinator,
            "--num-processes",
            "2",
            "--process-id",
            str(i),
        ]
        for i in range(2)
    ]


@pytest.mark.slow
def test_cli_simulate_over_two_processes_equals_one(tmp_path, monkeypatch, capsys):
    csv = tmp_path / "scenes.csv"
    _scenes_csv(csv, 8_001)  # the last chunk: one row for process 0, none for process 1
    single, multi = tmp_path / "single.csv", tmp_path / "multi.csv"
    rc, _, _ = cli_in_process(
        monkeypatch,
        capsys,
        "simulate",
        csv,
        "--material",
        MATERIAL,
        "--out",
        single,
        "--outputs",
        ",".join(OUTPUTS),
        "--chunk-rows",
        "4000",
        "--quiet",
    )
    assert rc == 0
    runs = _finish(_launch(_cli_commands(csv, multi, f"127.0.0.1:{_free_port()}")))
    assert [r[0] for r in runs] == [0, 0], runs[0][2][-2000:] + runs[1][2][-2000:]
    assert "by 2 processes" in runs[0][1] and "warning: 9 of 8,001 scenes are invalid" in runs[0][2]
    a, b = pd.read_csv(single), pd.read_csv(multi)
    assert list(a.columns) == list(b.columns) and len(a) == len(b) == 8_001
    np.testing.assert_array_equal(
        a[["valid", "status"]].to_numpy(), b[["valid", "status"]].to_numpy()
    )
    np.testing.assert_allclose(b.to_numpy(float), a.to_numpy(float), rtol=1e-13, atol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["multi.csv", "scenes.csv", "single.csv"]


@pytest.mark.parametrize("env", [ENV, ONE_DEVICE_ENV], ids=["two devices each", "one device each"])
def test_cli_simulate_process_killed_mid_run(tmp_path, env):
    """Process 1 is killed (SIGKILL) once process 0 has written its first chunk: process 0 must stop
    with the lost-process error (exit 5) well within the heartbeat timeout, and no output or
    temporary file remains. With one device per process (main aborted there with SIGABRT, exit 134,
    from the distributed runtime's heartbeat thread, after a Gloo error it did not recognize) as
    with two."""
    csv, out = tmp_path / "scenes.csv", tmp_path / "out.csv"
    _scenes_csv(csv, 200_003)
    procs = _launch(
        _cli_commands(
            csv,
            out,
            f"127.0.0.1:{_free_port()}",
            extra=["--heartbeat-timeout", "20"],
            quiet=(False, True),
        ),
        env=env,
    )
    try:
        seen, deadline = "", time.monotonic() + TIMEOUT
        while "scenes" not in seen and time.monotonic() < deadline and procs[0].poll() is None:
            seen += procs[0].stderr.read(1)  # the progress bar, after the first gathered chunk
        assert "scenes" in seen, seen
        procs[1].send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        (rc, _, err), _ = _finish(procs, timeout=120)
        waited = time.monotonic() - killed_at
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert rc == 5, err[-3000:]
    assert "another process failed or lost contact" in err and "no output was written" in err, err[
        -3000:
    ]
    assert waited < 60, waited
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenes.csv"]


@pytest.mark.slow
def test_cli_simulate_peer_that_never_starts(tmp_path):
    """Process 1 of 2 never starts: process 0 gives up after --heartbeat-timeout (not after 5
    minutes, as main did, and not by aborting): exit 5, the reason, no output."""
    csv, out = tmp_path / "scenes.csv", tmp_path / "out.csv"
    _scenes_csv(csv, 1_000)
    started = time.monotonic()
    ((rc, _, err),) = _finish(
        _launch(
            _cli_commands(
                csv, out, f"127.0.0.1:{_free_port()}", extra=["--heartbeat-timeout", "10"]
            )[:1],
            env=ONE_DEVICE_ENV,
        )
    )
    assert rc == 5, err[-3000:]
    assert (
        "could not start within --heartbeat-timeout 10 s" in err and "no output was written" in err
    ), err[-2000:]
    assert time.monotonic() - started < 90
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenes.csv"]


@pytest.mark.slow
def test_fit_starts_and_bootstrap_over_two_processes_equal_one(tmp_path):
    """fitting.fit's 4 starts and bootstrap's refits are split over the 4 devices of both processes;
    the fitted parameters and every refit equal the single-process run's to 1e-6 of the refits'
    spread. Not to rounding level as the elementwise forward runs: each solve stops once its
    relative step falls below xtol = 1e-10, and G'' is poorly determined by these data: the fit puts
    it at 72 Pa (tan_G = 2e-5), near the tan_G -> 0 edge, and its refits span 170 Pa to 0.4 MPa
    along a valley where the loss barely changes. There the programs' rounding moves where a refit
    stops: by 3.7e-4 and 2e-6 relative at 529 Pa and 178 Pa (8e-5 and 3e-6 with the Taylor model's
    earlier stencil), by 3e-9 or less for the other 20 refits. So the G'' refits are compared to
    1e-3 relative, and their percentiles and standard deviation, which the bootstrap reports, to
    1e-6 of the spread, as the other parameters' refits are."""
    from multiprocess_worker import N_RESAMPLES, bootstrap_samples

    coordinator = f"127.0.0.1:{_free_port()}"
    files = [tmp_path / f"p{i}.npz" for i in range(2)]
    runs = _finish(
        _launch(
            [
                [sys.executable, str(WORKER), coordinator, "2", str(i), str(files[i]), "bootstrap"]
                for i in range(2)
            ]
        )
    )
    for rc, so, se in runs:
        assert rc == 0, se[-3000:]
    reference = bootstrap_samples()
    assert reference["E_loss"].size >= N_RESAMPLES // 2  # refits that converged
    for f in files:
        got = np.load(f)
        assert int(got["devices"]) == 4
        assert float(got["converged"]) == float(reference["converged"])
        for k in ("E_storage", "E_loss", "G_storage", "G_loss"):
            spread = np.std(reference[k])
            assert spread > 0, k
            assert np.max(np.abs(got[f"fit_{k}"] - reference[f"fit_{k}"])) <= 1e-6 * spread, k
            diff = np.abs(got[k] - reference[k])
            assert np.all(diff <= (1e-3 * reference[k] if k == "G_loss" else 1e-6 * spread)), k
            q = [2.5, 16, 50, 84, 97.5]
            np.testing.assert_allclose(
                np.percentile(got[k], q),
                np.percentile(reference[k], q),
                rtol=0,
                atol=1e-6 * spread,
                err_msg=k,
            )
            assert abs(np.std(got[k]) - spread) <= 1e-6 * spread, k
