"""The trust-region Levenberg-Marquardt pieces against independent references: the trust-region step
against a dense numpy search over lambda, the normal equations against an explicit numpy Jacobian,
and the solver on a textbook problem against scipy's least_squares."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import fitting
from fitting._solver import trust_region as _tr
from fitting._solver.base import Objective

_step = jax.jit(_tr.trust_region_step)


def _random_problem(seed, k=5, rank=None):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((40, k)) * np.geomspace(1.0, 1e-3, k)  # condition number ~1e6 in J^T J
    if rank is not None:
        J[:, rank:] = 0.0  # structurally zero columns
    r = rng.standard_normal(40)
    return J.T @ J, J.T @ r


def _model(H, g, d):
    return g @ d + 0.5 * d @ H @ d


@pytest.mark.parametrize("scale", [1.0, 1e12])
@pytest.mark.parametrize("seed", range(4))
def test_step_minimizes_the_model_in_the_region(seed, scale):
    """scale: J^T J and J^T r of 1e5 rows reach eigenvalues of 1e11-1e12 (the step is the same;
    lambda scales with them)."""
    H, g = _random_problem(seed)
    H, g = scale * H, scale * g
    gn = -np.linalg.solve(H, g)
    for radius in (2.0 * np.linalg.norm(gn), 0.3 * np.linalg.norm(gn), 1e-3 * np.linalg.norm(gn)):
        d, inside = map(np.asarray, _step(jnp.asarray(H), jnp.asarray(g), radius))
        d_host, _ = _tr.trust_region_step(H, g, np.asarray(radius), xp=np)  # the host loop's
        np.testing.assert_allclose(d_host, d, rtol=1e-9, atol=1e-12 * radius)
        if radius > np.linalg.norm(gn):
            assert inside and np.allclose(d, gn, rtol=1e-10)
            continue
        assert not inside
        assert np.linalg.norm(d) == pytest.approx(radius, rel=1e-6)
        # reference: the boundary minimizer d(lam) = -(H + lam I)^-1 g, lam found by bisection in
        # numpy
        lo, hi = 0.0, 1e6 * np.abs(H).max()
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (
                (mid, hi)
                if np.linalg.norm(np.linalg.solve(H + mid * np.eye(5), g)) > radius
                else (lo, mid)
            )
        ref = -np.linalg.solve(H + hi * np.eye(5), g)
        np.testing.assert_allclose(d, ref, rtol=1e-5, atol=1e-9 * radius)
        assert _model(H, g, d) <= _model(H, g, ref) + 1e-12 * abs(_model(H, g, ref))


def test_zero_columns_are_left_alone():
    H, g = _random_problem(7, rank=3)
    for radius in (1e3, 1e-2):
        d = np.asarray(_step(jnp.asarray(H), jnp.asarray(g), radius)[0])
        assert np.all(np.isfinite(d)) and np.all(d[3:] == 0.0)
        assert np.linalg.norm(d) <= radius * (1 + 1e-9)


def test_normal_equations_against_an_explicit_jacobian():
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 2.0, 30)
    y = rng.standard_normal(30)

    def residuals(z):  # a pytree of two residual arrays, as the fit passes them
        return (z[0] * jnp.exp(-z[1] * t) - y, 0.1 * (z[2] * t**2 - y))

    z = jnp.asarray([1.3, 0.7, -0.4])
    _, H, g, cost = jax.jit(lambda zz: _tr.normal_equations(residuals, zz))(z)
    zz = np.asarray(z)
    J = np.concatenate(
        [
            np.stack([np.exp(-zz[1] * t), -zz[0] * t * np.exp(-zz[1] * t), 0 * t], axis=1),
            np.stack([0 * t, 0 * t, 0.1 * t**2], axis=1),
        ]
    )
    r = np.concatenate([zz[0] * np.exp(-zz[1] * t) - y, 0.1 * (zz[2] * t**2 - y)])
    np.testing.assert_allclose(np.asarray(H), J.T @ J, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g), J.T @ r, rtol=1e-12)
    assert float(cost) == pytest.approx(0.5 * r @ r, rel=1e-12)


def test_solver_reaches_the_scipy_optimum_of_a_textbook_problem():
    """Exponential decay plus offset, noisy (NIST-style), from a poor start."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, 200)
    y = 3.0 * np.exp(-0.4 * t) + 0.5 + 0.01 * rng.standard_normal(t.size)

    def res_np(z):
        return z[0] * np.exp(-z[1] * t) + z[2] - y

    def res_jax(z):
        return z[0] * jnp.exp(-z[1] * t) + z[2] - y

    z0 = np.array([1.0, 1.5, 0.0])
    ref = least_squares(res_np, z0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    objective = Objective(res_jax, None, t.size)
    solve = jax.jit(lambda z: fitting.LevenbergMarquardt().minimize(objective, z, 1e-12, 100))
    z, loss, gnorm, steps, _, result, _ = solve(jnp.asarray(z0))
    assert fitting.RESULTS.converged(int(result)) and int(steps) < 30
    np.testing.assert_allclose(np.asarray(z), ref.x, rtol=1e-8)
    assert float(loss) * t.size == pytest.approx(ref.cost, rel=1e-10)


def test_the_loop_on_the_host_takes_the_compiled_loops_steps():
    """``minimize_starts_on_host`` (the iterations in numpy around a compiled evaluation, over all
    starts at once) and ``minimize`` (a compiled while_loop, vmapped over the starts) from 4 starts
    of the textbook problem above: the same optimum as scipy's least_squares and the same steps, the
    history included. A start that has stopped keeps its state while the others go on (the starts
    need 2 to 16 steps)."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, 200)
    y = 3.0 * np.exp(-0.4 * t) + 0.5 + 0.01 * rng.standard_normal(t.size)

    def res_jax(z):
        return z[0] * jnp.exp(-z[1] * t) + z[2] - y

    Z0 = np.array([[1.0, 1.5, 0.0], [3.0, 0.4, 0.5], [10.0, 0.05, -2.0], [0.5, 3.0, 1.0]])
    config = fitting.LevenbergMarquardt()
    objective = Objective(res_jax, None, t.size)
    compiled = jax.jit(jax.vmap(lambda z: config.minimize(objective, z, 1e-12, 100)))(
        jnp.asarray(Z0)
    )
    evaluate = jax.jit(jax.vmap(lambda z: _tr.evaluate(res_jax, z, False)))
    host = config.minimize_starts_on_host(
        lambda Z: jax.device_get(evaluate(Z)), Z0, t.size, 1e-12, 100
    )
    ref = least_squares(
        lambda z: z[0] * np.exp(-z[1] * t) + z[2] - y,
        Z0[0],
        method="lm",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    z, loss, _, steps, hist, result = (np.asarray(a) for a in host[:6])
    assert fitting.RESULTS.converged(result).all() and len(set(steps.tolist())) > 1
    np.testing.assert_allclose(z, np.broadcast_to(ref.x, z.shape), rtol=1e-8)
    np.testing.assert_array_equal(steps, np.asarray(compiled[3]))
    np.testing.assert_allclose(z, np.asarray(compiled[0]), rtol=1e-12)
    np.testing.assert_allclose(hist, np.asarray(compiled[4]), rtol=1e-10)


@pytest.mark.slow
def test_fit_in_float32_converges_by_the_xtol_test():
    """Without x64 (the library follows the dtype) the LM fit stops on its xtol test, floored at 16
    eps: a Gauss-Newton step below 1e-10 relative is not representable in float32, and |grad| <
    1e-10 is out of reach."""
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    code = textwrap.dedent("""
        import sys
        sys.path.insert(0, "tests")
        import jax, numpy as np
        import fitting
        import viscoimpact_jax as vi
        from test_fit import AS_FITTED, TRUTH as truth, scenes, truth_observations
        assert not jax.config.jax_enable_x64
        sc, obs = truth_observations(sc=scenes(100))
        obs = {k: v.astype(np.float64) for k, v in obs.items()}
        imp = fitting.Impacts.from_arrays(*sc, **obs)
        init = dict(E_storage=25e6, E_loss=3e6, G_storage=9e6, G_loss=2e6, k_p=1.3)
        res = fitting.fit(imp, optimizer=fitting.LevenbergMarquardt(), method=vi.ClosedForm(),
                          globalize=False, init=init,
                          **AS_FITTED)
        assert res.material.E_storage.dtype == np.float32
        assert res.converged, res.status
        worst = max(abs(res.parameters[k] / v - 1) for k, v in truth.items())
        assert worst < 1e-3, worst
        print("ok", worst)
    """)
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=300
    )
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr[-2000:]


@pytest.mark.slow
def test_solvers_share_one_interface_and_their_results():
    """Every solver minimizes the same Objective through minimize_starts and reports a RESULTS code:
    the minimum of a Rosenbrock least-squares problem (known: z = (1, 1)), max_steps_reached when
    stopped early by max_steps or by the traced step limit, nonfinite where the loss is not finite;
    a bare optax transformation is wrapped in Optax."""
    import optax

    from fitting._solver.solvers import Objective, as_solver

    def residuals(z):
        return (jnp.stack([10.0 * (z[1] - z[0] ** 2), 1.0 - z[0]]),)

    def loss(z):
        return 0.5 * jnp.sum(residuals(z)[0] ** 2) / 2.0

    obj = Objective(residuals, loss, 2)
    Z0 = jnp.array([[-1.2, 1.0], [0.5, 0.5]])
    assert isinstance(as_solver(optax.adam(1e-2)), fitting.Optax)
    R = fitting.RESULTS
    for solver, steps in (
        (fitting.LevenbergMarquardt(), 200),
        (fitting.LBFGS(), 500),
        (fitting.Optimistix(), 200),
    ):
        sol = jax.jit(lambda z: solver.minimize_starts(obj, z, 1e-10, steps))(Z0)
        np.testing.assert_allclose(sol.z, 1.0, atol=1e-6)
        assert np.all(R.converged(np.asarray(sol.result)))
        # the traced limit below covers it (one compile fewer)
        if not isinstance(solver, fitting.Optimistix):
            short = solver.minimize_starts(obj, Z0, 1e-14, 2)
            assert np.all(np.asarray(short.result) == R.MAX_STEPS_REACHED)
        # a traced step limit below the static max_steps stops the solve there (the globalization's
        # ranking)
        capped = jax.jit(
            lambda z, cap: solver.minimize_starts(obj._replace(step_limit=cap), z, 1e-14, steps)
        )(Z0, jnp.asarray(3, jnp.int32))
        np.testing.assert_array_equal(np.asarray(capped.steps), 3)
        assert np.all(np.asarray(capped.result) == R.MAX_STEPS_REACHED)
    bad = fitting.LevenbergMarquardt().minimize_starts(
        Objective(lambda z: (z * jnp.inf,), loss, 2), Z0, 1e-10, 5
    )
    assert np.all(np.asarray(bad.result) == R.NONFINITE)


def test_a_noisy_model_at_its_optimum_converges_by_the_ftol_test():
    """Residuals with a deterministic noise of 1e-6 that their derivatives do not see (as an
    adaptive integrator's error): at the least-squares optimum no trial step lowers the cost, the
    trust radius collapses with |grad| > tol and a Gauss-Newton step above xtol, and the model
    predicts a decrease far below ftol times the cost. The fit is converged there
    (RESULTS.DECREASE_BELOW_FTOL) at numpy's lstsq solution; without the noise the gradient test
    ends it."""
    from fitting._solver.solvers import Objective

    rng = np.random.default_rng(3)
    A, b = (
        rng.standard_normal((50, 3)),
        rng.standard_normal(50),
    )  # inconsistent: the optimum's cost is O(1)
    z_ls = np.linalg.lstsq(A, b, rcond=None)[0]

    def residuals(z, noise):
        smooth = jnp.asarray(A) @ z - jnp.asarray(b)
        return (smooth + noise * jax.lax.stop_gradient(jnp.sin(1e8 * (smooth + jnp.arange(50.0)))),)

    R = fitting.RESULTS
    for noise, code in ((1e-6, R.DECREASE_BELOW_FTOL), (0.0, R.SUCCESSFUL)):
        obj = Objective(lambda z: residuals(z, noise), None, 50)
        sol = jax.jit(lambda z: fitting.LevenbergMarquardt().minimize_starts(obj, z, 1e-13, 200))(
            jnp.zeros((1, 3))
        )
        assert int(sol.result[0]) == code, (noise, int(sol.result[0]), float(sol.gnorm[0]))
        np.testing.assert_allclose(np.asarray(sol.z[0]), z_ls, rtol=0, atol=1e-5)


def test_lbfgs_stops_where_a_float32_loss_is_flat_to_its_rounding():
    """A float32 least-squares loss (column scales 1, 0.1, 0.01) at its optimum: |grad| cannot reach
    tol, and every line search fails. LBFGS stops there (RESULTS.STALLED, not converged) at numpy's
    float64 lstsq solution to float32 accuracy, well before max_steps. The loss is counted on the
    host: a start that has stopped must not keep the batch's line searches at their 20 trials (21578
    evaluations for these two starts over 300 steps without the stop). In float64 the same problem
    converges by the gradient test."""
    from fitting._solver.solvers import Objective

    rng = np.random.default_rng(3)
    A, b = rng.standard_normal((50, 3)) * np.array([1.0, 0.1, 0.01]), rng.standard_normal(50)
    z_ls = np.linalg.lstsq(A, b, rcond=None)[0]
    calls = [0]

    def count(_):
        calls[0] += 1

    R = fitting.RESULTS
    for dtype, code in ((np.float32, R.STALLED), (np.float64, R.SUCCESSFUL)):
        Ad, bd = jnp.asarray(A, dtype), jnp.asarray(b, dtype)

        def loss(z):
            jax.debug.callback(count, z)
            return 0.5 * jnp.sum((Ad @ z - bd) ** 2) / 50

        obj = Objective(lambda z: (Ad @ z - bd,), loss, 50)
        calls[0] = 0
        Z0 = jnp.asarray(np.stack([np.zeros(3), z_ls + 1e-3]), dtype)
        sol = jax.block_until_ready(
            jax.jit(lambda z: fitting.LBFGS().minimize_starts(obj, z, 1e-13, 300))(Z0)
        )
        np.testing.assert_array_equal(np.asarray(sol.result), code)
        assert np.all(np.asarray(sol.steps) < 150), np.asarray(sol.steps)
        assert calls[0] < 5000, calls[0]
        err = np.abs(np.asarray(sol.z, np.float64) - z_ls).max(axis=1) / np.abs(z_ls).max()
        assert np.all(err < (1e-6 if dtype == np.float32 else 1e-12)), err


def test_a_stalled_fit_is_reported_as_not_converged_with_what_to_do():
    """An LBFGS stall, and a solver that stopped before max_steps without passing a test (no trial
    step lowered the cost), are STALLED; only a solver that used all max_steps is MAX_STEPS."""
    from fitting._fit import _status_text

    R, S = fitting.RESULTS, fitting.FitStatus
    cases = (
        (
            np.float32,
            R.STALLED,
            7,
            S.STALLED,
            "the line search failed",
            "float32: use float64 data or",
        ),
        (np.float64, R.STALLED, 7, S.STALLED, "the line search failed", "use the default"),
        (
            np.float32,
            R.MAX_STEPS_REACHED,
            3,
            S.STALLED,
            "no trial step lowered the cost after 3 of",
            "use float64",
        ),
        (np.float64, R.MAX_STEPS_REACHED, 500, S.MAX_STEPS, "|grad|", "(max_steps = 500)"),
    )
    for dtype, code, steps, status_expected, words, hint in cases:
        run = {
            "loss": np.array([2e-4], dtype),
            "runaway": np.array([False]),
            "steps": np.array([steps]),
            "gnorm": np.array([6e-7], dtype),
            "result": np.array([int(code)]),
        }
        status, text = _status_text(run, 0, 1e-10, 500, 8.0)
        assert status is status_expected and not status.converged
        assert text.startswith("not converged: ") and words in text and hint in text, text


def test_in_float32_the_ftol_test_asks_for_no_less_than_the_costs_rounding():
    """The noisy least-squares problem above in float32, with a noise of 1e-4 that the derivatives
    do not see: the model predicts a relative decrease of about 1e-8, below the float32 cost's own
    rounding, and the trust radius collapses. The ftol test (at least 16 eps) calls that converged,
    at numpy's float64 lstsq solution to the noise's size; ftol = 1e-12 alone left it 'not
    converged' after 12 of 200 steps."""
    from fitting._solver.solvers import Objective

    rng = np.random.default_rng(3)
    A, b = rng.standard_normal((50, 3)), rng.standard_normal(50)
    z_ls = np.linalg.lstsq(A, b, rcond=None)[0]
    Af, bf = jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32)
    rows = jnp.arange(50.0, dtype=jnp.float32)

    def residuals(z):
        smooth = Af @ z - bf
        return (smooth + 1e-4 * jax.lax.stop_gradient(jnp.sin(1e8 * (smooth + rows))),)

    obj = Objective(residuals, None, 50)
    sol = jax.jit(lambda z: fitting.LevenbergMarquardt().minimize_starts(obj, z, 1e-13, 200))(
        jnp.zeros((1, 3), jnp.float32)
    )
    assert int(sol.result[0]) == fitting.RESULTS.DECREASE_BELOW_FTOL, (
        int(sol.result[0]),
        int(sol.steps[0]),
    )
    assert int(sol.steps[0]) < 200
    np.testing.assert_allclose(np.asarray(sol.z[0], np.float64), z_ls, rtol=0, atol=5e-5)
    assert _tr.ftol_of(fitting.LevenbergMarquardt(), np.float64) == 1e-12
