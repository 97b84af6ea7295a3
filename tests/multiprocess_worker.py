"""One process of the jax.distributed runs of tests/test_multiprocess.py (and of the README's
example):

    python tests/multiprocess_worker.py COORDINATOR NUM_PROCESSES PROCESS_ID OUT.npz [bootstrap]

runs ``simulate_batch`` on ``scenes(N_SCENES)`` with full inputs in every process and saves every
result it got back; with ``bootstrap``, ``fitting.bootstrap`` of ``impacts()`` (its refits sharded
over both processes). Not a test module (no test_ prefix): the test starts it in fresh processes."""

from __future__ import annotations

import sys

import numpy as np

N_SCENES = (
    200_003  # a multiple of nothing: the chunks, the devices and the processes all need padding
)
OUTPUTS = ("restitution", "contact_time", "v_tangential_exit", "spin_exit")


def scenes(n: int) -> dict:
    """Seeded scene fields [SI]: steel-like spheres of 1-20 mm at 0.1-10 m/s, 5-85 degrees, some
    spin, and every 1000th scene too deep for the model (an invalid row among valid ones)."""
    rng = np.random.default_rng(20261216)
    radius = 10 ** rng.uniform(-3, np.log10(0.02), n)
    speed = 10 ** rng.uniform(-1, 1, n)
    angle = np.radians(rng.uniform(5, 85, n))
    mass = 4 / 3 * np.pi * radius**3 * 7800.0
    mass[::1000] *= 1e12
    return dict(
        radius=radius,
        mass=mass,
        v_normal=speed * np.sin(angle),
        v_tangential=speed * np.cos(angle),
        spin=rng.uniform(-50, 50, n),
    )


def material():
    import viscoimpact_jax as vi

    return vi.Material.from_poisson(2e6, 0.2, 0.5, 0.2, np.sqrt(2.0), 1.0)


N_RESAMPLES = 24


def impacts():
    """40 closed-form rebounds of the worked example's material at 0.1-0.5 m/s and 20-70 degrees, 1
    % noise."""
    import viscoimpact_jax as vi
    from fitting import Impacts

    rng = np.random.default_rng(7)
    speed, angle = rng.uniform(0.1, 0.5, 40), np.radians(rng.uniform(20, 70, 40))
    scene = vi.Scene.sphere(
        np.full(40, 0.01), 7800.0, speed * np.sin(angle), speed * np.cos(angle), 0.0
    )
    r = vi.simulate(material(), scene, method=vi.ClosedForm())
    noisy = {
        k: np.asarray(getattr(r, k)) * (1 + 0.01 * rng.standard_normal(40))
        for k in ("restitution", "contact_time", "v_tangential_exit")
    }
    return Impacts.from_arrays(
        scene.radius, scene.mass, scene.v_normal, scene.v_tangential, 0.0, **noisy
    )


def bootstrap_samples():
    """A fit with 4 starts (over the 4 devices of both processes) and its bootstrap refits (closed
    form, k_p fixed): {"fit_" + parameter: value, parameter: refits, "converged": fraction}."""
    import fitting
    import viscoimpact_jax as vi

    data = impacts()
    # nothing held: G'' of these data lies along a valley near tan_G -> 0, where a hold's refit ends
    # within xtol at a point that the processes' rounding moves (the comparison is of the starts and
    # refits themselves)
    result = fitting.fit(
        data,
        method=vi.ClosedForm(),
        fix={"k_p": np.sqrt(2.0)},
        n_starts=4,
        globalize=False,
        hold=False,
    )
    iv = fitting.bootstrap(data, N_RESAMPLES, result=result, fix={"k_p": np.sqrt(2.0)})
    fitted = {f"fit_{k}": np.asarray(v) for k, v in result.parameters.items()}
    return (
        fitted
        | {k: np.asarray(v) for k, v in iv.samples.items()}
        | {"converged": np.asarray(iv.converged_fraction)}
    )


def main(argv) -> int:
    coordinator, count, index, out = argv[0], int(argv[1]), int(argv[2]), argv[3]
    import jax

    jax.distributed.initialize(
        coordinator, num_processes=count, process_id=index, heartbeat_timeout_seconds=20
    )
    jax.config.update("jax_enable_x64", True)
    import viscoimpact_jax as vi

    if argv[4:] == ["bootstrap"]:
        np.savez(out, devices=len(jax.devices()), **bootstrap_samples())
        return 0
    r = vi.simulate_batch(
        material(), vi.Scene(**scenes(N_SCENES)), outputs=OUTPUTS, chunk_size=65_536
    )
    np.savez(out, devices=len(jax.devices()), local_devices=len(jax.local_devices()), **r)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
