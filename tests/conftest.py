"""Tests run in float64 with rank promotion raising (diffrax/optimistix style); float32 subsets cast
inputs."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import math  # noqa: E402

import pytest  # noqa: E402

import viscoimpact_jax as vi  # noqa: E402


@pytest.fixture(scope="session")
def example():
    """The worked example of section 5 (float64)."""
    material = vi.Material.from_poisson(2e6, 0.2, 0.5, 0.2, math.sqrt(2.0), 1.0)
    scene = vi.Scene.sphere(0.01, 7800.0, 1.0, 1.0, 0.0)
    return material, scene


def pytest_addoption(parser):
    parser.addoption(
        "--full",
        action="store_true",
        default=False,
        help="run the full suite: also the tests marked slow (minutes of compilation each)",
    )


# parametrized cases of the full tier whose other cases stay in the fast tier (a whole test of the
# full tier carries @pytest.mark.slow): the numerical method's and the costly parameters' cases
SLOW_CASES = {
    "tests/test_rate.py::test_zener_limits_are_elastic_materials[1000000.0-E_unrelaxed]",
    "tests/test_multiprocess.py::test_cli_simulate_process_killed_mid_run[two devices each]",
    "tests/test_fit.py::test_the_normal_presolve_on_the_host_is_the_levenberg_marquardt_optimum[similarity]",
    "tests/test_bootstrap.py::test_each_refit_starts_one_gauss_newton_step_from_the_point_estimate[residuals]",
    "tests/test_domain.py::test_a_second_eager_call_of_the_same_shapes_compiles_nothing[Numerical]",
    "tests/test_bootstrap.py::test_bootstrap_agrees_with_gauss_newton_in_the_linear_regime[residuals-0.1]",
    "tests/test_bootstrap.py::test_each_refit_starts_one_gauss_newton_step_from_the_point_estimate[cases]",
    "tests/test_friction.py::test_matches_an_independent_scipy_event_integration[overlap]",
    "tests/test_rate.py::test_zener_limits_are_elastic_materials[1e-12-E_relaxed]",
    "tests/test_similarity.py::test_worked_example_and_edges_against_scipy[force]",
    "tests/test_edges.py::test_edge_grid_float64[numerical]",
    "tests/test_edges.py::test_edge_grid_float32[numerical]",
    "tests/test_edges.py::test_trajectory_at_contact_start_and_end[numerical]",
    "tests/test_sensitivity.py::test_matches_central_differences[numerical]",
    "tests/test_rate_fit.py::test_each_model_recovered_within_three_sigma[zener]",
    "tests/test_rate_fit.py::test_each_model_recovered_within_three_sigma[fractional-zener]",
    "tests/test_rate_fit.py::test_each_model_recovered_within_three_sigma[prony]",
    "tests/test_convention.py::test_angular_momentum_about_the_contact_point_is_conserved[0.8--60.0-method2]",
    "tests/test_convention.py::test_angular_momentum_about_the_contact_point_is_conserved[0.3-45.0-method2]",
    "tests/test_convention.py::test_angular_momentum_about_the_contact_point_is_conserved[-0.5-20.0-method2]",
    "tests/test_convention.py::test_angular_momentum_about_the_contact_point_is_conserved[0.0-80.0-method2]",
    "tests/test_bootstrap.py::test_taylor_starts_reach_the_same_refits[residuals]",
    "tests/test_bootstrap.py::test_bootstrap_agrees_with_gauss_newton_in_the_linear_regime[cases-0.25]",
    "tests/test_rate.py::test_fixed_point_and_its_implicit_derivative[zener]",
    "tests/test_rate.py::test_fixed_point_and_its_implicit_derivative[fractional-zener]",
    "tests/test_rate.py::test_fixed_point_and_its_implicit_derivative[prony]",
}


def pytest_collection_modifyitems(config, items):
    """Without --full, the tests marked slow (or listed in SLOW_CASES) are deselected: the fast
    tier, a few minutes on two cores. The full tier runs them all."""
    for item in items:
        if item.nodeid in SLOW_CASES:
            item.add_marker(pytest.mark.slow)
    if config.getoption("--full"):
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]
