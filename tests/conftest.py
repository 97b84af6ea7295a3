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


def pytest_collection_modifyitems(config, items):
    """Without --full, the tests marked slow are deselected: the fast tier."""
    if config.getoption("--full"):
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]
