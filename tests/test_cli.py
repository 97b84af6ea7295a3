"""The viscoimpact command line (subprocess: exit codes and files)."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from helpers import BACKEND_COMPILE, LOWERING, jax_events

ROOT = Path(__file__).resolve().parents[1]


# the CLI's persistent compilation cache goes to a folder of this test session, never the user's
# ~/.cache
CACHE_DIR = tempfile.mkdtemp(prefix="viscoimpact-test-cache-")
atexit.register(shutil.rmtree, CACHE_DIR, True)


def run_cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "VISCOIMPACT_CACHE_DIR": CACHE_DIR}
    return subprocess.run(
        [sys.executable, "-m", "fitting.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        env=env,
    )


def test_compilation_cache_dir_resolution():
    """VISCOIMPACT_CACHE_DIR wins, 'off' disables, then $XDG_CACHE_HOME/viscoimpact, then
    ~/.cache/viscoimpact."""
    from fitting.cli import compilation_cache_dir

    assert (
        compilation_cache_dir({"VISCOIMPACT_CACHE_DIR": "/x/y", "XDG_CACHE_HOME": "/c"}) == "/x/y"
    )
    assert compilation_cache_dir({"VISCOIMPACT_CACHE_DIR": "off", "XDG_CACHE_HOME": "/c"}) is None
    assert compilation_cache_dir({"XDG_CACHE_HOME": "/c"}) == os.path.join("/c", "viscoimpact")
    assert compilation_cache_dir({}) == os.path.join(
        os.path.expanduser("~"), ".cache", "viscoimpact"
    )


def test_serialized_programs_round_trip(tmp_path):
    """fitting._compile.stored: a program is exported and compiled to the folder on first use and
    its executable loaded from it later, with the plain jitted function's results; a damaged
    executable is compiled again from the exported program, a damaged exported program is exported
    again; traced arguments and a callable static argument bypass it."""
    import functools

    import jax
    import jax.numpy as jnp
    import numpy as np

    from fitting._compile import stored as _serialized

    @functools.partial(jax.jit, static_argnames=("power",))
    def f(x, d, *, power):
        return {"y": jnp.sum(x**power) + d["a"], "z": (x * d["a"],)}

    g = _serialized.serialized(f, ("power",))
    x, d = np.linspace(0.0, 1.0, 7), {"a": np.float32(2.0)}
    want = jax.device_get(f(x, d, power=3))
    try:
        _serialized.enable(str(tmp_path))
        got = jax.device_get(g(x, d, power=3))
        files = list((tmp_path / "programs").glob("*.jax"))
        executables = list((tmp_path / "programs").glob("*.xla"))
        assert len(files) == 1 and len(executables) == 1
        _serialized.enable(str(tmp_path))  # a new process: nothing loaded yet
        with jax_events(LOWERING) as lowered, jax_events(BACKEND_COMPILE) as compiled:
            again = jax.device_get(g(x, d, power=3))
        # the stored executable, neither lowered nor compiled again
        assert lowered == [] and compiled == []
        assert jax.tree_util.tree_all(jax.tree_util.tree_map(np.array_equal, again, want))
        executables[0].write_bytes(b"damaged")
        _serialized.enable(str(tmp_path))
        with jax_events(LOWERING) as lowered:
            assert jax.device_get(g(x, d, power=3))["y"] == want["y"]
        # compiled again from the stored exported program, and stored again
        assert len(lowered) == 1
        _serialized.enable(str(tmp_path))
        with jax_events(LOWERING) as lowered:
            assert jax.device_get(g(x, d, power=3))["y"] == want["y"]
        assert lowered == []
        files[0].write_bytes(b"damaged")
        executables[0].unlink()
        _serialized.enable(str(tmp_path))
        assert jax.device_get(g(x, d, power=3))["y"] == want["y"]
        blocker = tmp_path / "a-file"
        blocker.write_text("")
        # a folder that cannot be created: warn, and run anyway
        _serialized.enable(str(blocker / "cache"))
        with pytest.warns(_serialized.ProgramStoreWarning, match="cannot store compiled programs"):
            assert jax.device_get(g(x, d, power=3))["y"] == want["y"]
        assert jax.grad(lambda xx: g(xx, d, power=3)["y"])(x) == pytest.approx(3 * x**2)
        h = _serialized.serialized(
            jax.jit(lambda v, *, op: op(v), static_argnames=("op",)), ("op",)
        )
        assert np.array_equal(np.asarray(h(x, op=jnp.sin)), np.asarray(jnp.sin(x)))
        # a callable has no stable key: not stored
        assert len(list((tmp_path / "programs").glob("*.jax"))) == 1

        @jax.tree_util.register_static
        class Tag:  # a pytree node that jax.export has no serialization for
            pass

        k = _serialized.serialized(jax.jit(lambda v: (v * 2, Tag())), ())
        assert np.array_equal(np.asarray(k(x)[0]), 2 * x) and isinstance(k(x)[1], Tag)
        assert len(list((tmp_path / "programs").glob("*.jax"))) == 1  # run plainly, not stored
    finally:
        _serialized.enable(None)
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(np.array_equal, got, want))


def test_a_stored_executable_that_calls_lapack_runs_in_a_fresh_process(tmp_path):
    """fitting._compile.stored: a stored executable that calls LAPACK (eigh, as the multi-start
    solves do) runs in a process that has lowered nothing. jaxlib takes LAPACK's function pointers
    only when it lowers a linear-algebra operation; a loaded executable without that crashed
    (``_lapack_ready``)."""
    script = (
        "import sys, jax, jax.numpy as jnp, numpy as np\n"
        "from fitting._compile import stored as _serialized\n"
        "f = _serialized.serialized(jax.jit(lambda a: jnp.linalg.eigh(a)[0]), ())\n"
        "_serialized.enable(sys.argv[1])\n"
        "print(np.asarray(f(np.array([[2.0, 1.0], [1.0, 2.0]], np.float32))).tolist())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    runs = [
        subprocess.run(
            [sys.executable, "-c", script, str(tmp_path)],
            capture_output=True,
            text=True,
            env=env,
            cwd=ROOT,
            timeout=300,
        )
        for _ in range(2)
    ]
    assert [p.returncode for p in runs] == [0, 0], runs[-1].stderr[-2000:]
    assert len(list((tmp_path / "programs").glob("*.xla"))) == 1  # the second run loaded it
    assert json.loads(runs[1].stdout) == pytest.approx([1.0, 3.0], rel=1e-6)


@pytest.mark.slow
def test_programs_of_an_upgraded_package_run_where_jaxs_cache_holds_their_code(tmp_path):
    """fitting._compile.stored after an upgrade, and after a damaged stored executable. An
    executable that JAX's persistent cache returns serializes without its kernels on XLA:CPU, and
    storing one made every later run fail ("Function add_divide_fusion not found"). So each
    version's stored programs compile under a name of their own (a new version's miss JAX's cache
    and compile afresh), and an executable that cache returned, as it does when a damaged one is
    compiled again, is not stored. Runs of two versions, then of the second with its executable
    damaged, then again; reference: numpy."""
    script = (
        "import sys, jax, jax.numpy as jnp, numpy as np\n"
        "from fitting._compile import stored as _serialized\n"
        "from fitting._compile.cache import CACHE\n"
        "jax.config.update('jax_compilation_cache_dir', sys.argv[1] + '/jax')\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "CACHE.digest = sys.argv[2]  # the package's version\n"
        "f = _serialized.serialized(jax.jit(lambda a: jnp.sin(a) / (a + 2.0)), ())\n"
        "_serialized.enable(sys.argv[1])\n"
        "print(np.asarray(f(np.linspace(0.0, 1.0, 5, dtype=np.float32))).tolist())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def run(version):
        return subprocess.run(
            [sys.executable, "-c", script, str(tmp_path), version],
            capture_output=True,
            text=True,
            env=env,
            cwd=ROOT,
            timeout=300,
        )

    runs = [run(v) for v in ("old", "new", "new")]
    stored = sorted((tmp_path / "programs").glob("*.xla"), key=lambda f: f.stat().st_mtime)
    assert len(stored) == 2  # each version compiled and stored its own
    stored[-1].write_bytes(stored[-1].read_bytes()[:100])  # the new version's, damaged
    runs += [run("new"), run("new")]
    assert [p.returncode for p in runs] == [0] * 5, [p.stderr[-1500:] for p in runs]
    x = np.linspace(0.0, 1.0, 5, dtype=np.float32)
    for p in runs:
        assert json.loads(p.stdout) == pytest.approx((np.sin(x) / (x + 2.0)).tolist(), rel=1e-6)
    # the damaged one was deleted (it does not verify), and not replaced by the executable JAX's
    # cache returned
    assert not stored[-1].exists()
    assert "does not verify" in runs[3].stderr


def test_quick_compile_programs_take_their_options_and_nest(tmp_path):
    """fitting._compile.quick: on the CPU a quick-compile program is compiled with its options (its
    optimized HLO differs from the default compile's), gives the plain jit's values, runs inside
    jit, vmap and grad (where JAX admits compiler options only on the outermost jit), and through a
    stored exported program."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from fitting._compile import quick as _quick_compile
    from fitting._compile import stored as _serialized

    def f(x, *, power):
        return jnp.sin(x) ** power * 2.0 + jnp.exp(x).sum()

    q = _quick_compile.quick_compile_jit(f, static_argnames=("power",))
    plain = jax.jit(f, static_argnames=("power",))
    x = np.linspace(0.0, 1.0, 100)  # at 9 elements both compiles emit the same HLO
    assert jax.default_backend() == "cpu"
    assert q.compiler_options() == {"xla_cpu_use_fusion_emitters": False}
    text = q.jitted().lower(x, power=2).compile().as_text()
    assert text != plain.lower(x, power=2).compile().as_text()
    want = np.asarray(plain(x, power=2))
    np.testing.assert_allclose(np.asarray(q(x, power=2)), want, rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(
        np.asarray(jax.jit(lambda v: q(v, power=2))(x)), want, rtol=1e-15, atol=0.0
    )
    np.testing.assert_allclose(
        np.asarray(jax.vmap(lambda v: q(v, power=2))(x[:, None]))[:, 0],
        [float(plain(v[None], power=2)[0]) for v in x],
        rtol=1e-15,
    )
    grad = jax.grad(lambda v: q(v, power=2).sum())(x)
    np.testing.assert_allclose(grad, 4.0 * np.sin(x) * np.cos(x) + x.size * np.exp(x), rtol=1e-12)
    g = _serialized.serialized(q, ("power",))
    try:
        _serialized.enable(str(tmp_path))
        np.testing.assert_allclose(np.asarray(g(x, power=2)), want, rtol=1e-15, atol=0.0)
        assert len(list((tmp_path / "programs").glob("*.jax"))) == 1
    finally:
        _serialized.enable(None)


def test_example_table_json_and_plot(tmp_path):
    out, png = tmp_path / "ex.json", tmp_path / "fig3.png"
    p = run_cli("example", "--json", str(out), "--plot", str(png))
    assert p.returncode == 0, p.stderr
    assert (
        "reproduced" in p.stdout
        and "not reproducible (docs/model.md B" in p.stdout
        and "within" in p.stdout
    )
    data = json.loads(out.read_text())
    for key in (
        "restitution",
        "max_compression",
        "omega_x",
        "delta_x",
        "compression_time",
        "contact_time",
        "omega_s",
        "delta_s",
        "v_normal_exit",
        "v_tangential_exit",
        "spin_exit",
        "C_x",
        "B_x",
        "C_s",
        "B_s",
        "F_s",
        "A",
        "B",
        "C",
        "valid",
        "ys_mm",
        "y_phi_mm",
        "y_mm",
    ):
        assert key in data, key
    assert len(data["ys_mm"]) == 5 and abs(data["ys_mm"][-1] - (-0.96416)) < 1e-4
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


def test_readme_test_commands_are_what_ci_runs():
    """The README opens with the fast tier's copy-paste command and names the full suite, which
    .ci/run runs."""
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    fast = ".venv/bin/python -m pytest -q"
    assert f"&& {fast}\n" in readme
    assert f"`{fast} --full`" in readme
    assert ci.rstrip().endswith(f"{fast} --full")
