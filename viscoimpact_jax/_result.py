"""Result pytrees and the status enum."""

from __future__ import annotations

import dataclasses
import enum

import jax


class StatusEnum(enum.IntEnum):
    """An int code with a message, the one style of the status enums of both packages: members are
    written ``NAME = code, "message"``; ``int(member)`` is the code a jitted function returns in an
    int array, ``member.message`` says it in words."""

    def __new__(cls, code: int, message: str):
        member = int.__new__(cls, code)
        member._value_ = code
        member.message = message
        return member


class Status(StatusEnum):
    """Why an entry of a result is (in)valid. Stored as an int array in ``Rebound.status``."""

    SUCCESSFUL = 0, "successful"
    NONFINITE_INPUT = 1, "an input is NaN or infinite (friction may be +inf)"
    NONPOSITIVE_INPUT = (
        2,
        "E', G', k_p, mass, radius and v_normal must be > 0; E'', G'', k_h, friction >= 0",
    )
    TAN_E_OUT_OF_DOMAIN = 3, "tan_E = E''/E' must be < 1/3 (Eq. 79)"
    TAN_G_OUT_OF_DOMAIN = 4, "tan_G = G''/G' must be < 1 (Eq. 83)"
    DEFORMATION_TOO_LARGE = 5, "q_xm = P_xm (1 - 5 x_m / (7 R)) must be > 0, i.e. x_m < 1.4 R"
    RESONANCE = 6, "omega_0s equals omega_x with G'' = 0: the closed form (66), (67) is singular"
    MAX_STEPS_REACHED = 7, "the numerical integration reached max_steps"
    NO_SEPARATION = 8, "the numerical integration found no end of contact"
    INACCURATE = (
        9,
        "the error estimate of the fixed-step tangential integration exceeds Similarity's "
        "tolerance: raise Similarity(steps=...) or use Numerical()",
    )
    SLIDING = (
        10,
        "friction is below friction_required: the contact slides, which this no-slip method does "
        "not model; use Numerical(), which integrates the stick-slip motion",
    )
    # set by a fit (its max_deformation), never by simulate
    LARGE_DEFORMATION = (
        11,
        "max_compression / radius exceeds the fit's max_deformation (0.1 by default: the paper's "
        "small-deformation premise)",
    )
    # the ranges: viscoimpact_jax._domain.RANGES
    OUT_OF_RANGE = (
        12,
        "an input lies beyond the range in which the arithmetic stays finite: positive fields "
        "within 1e-150-1e150 (float64) or 1e-30-1e30 (float32)",
    )
    NONFINITE_RESULT = (
        13,
        "the arithmetic of this entry overflowed to NaN or inf; its outputs are 0, flagged",
    )


# statuses set by a solver, not by the validity domain
SOLVER_STATUSES = (
    Status.MAX_STEPS_REACHED,
    Status.NO_SEPARATION,
    Status.INACCURATE,
    Status.SLIDING,
    Status.NONFINITE_RESULT,
)


def _pytree(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


@_pytree
class Rebound:
    """Outcome of one impact (arrays when batched). Units are SI.

    restitution: k_x, normal restitution coefficient, Eq. (39) [-].
    max_compression: x_m, maximum indentation, Eq. (41) [m].
    compression_time: tau_1, time of maximum compression, Eq. (36) [s].
    contact_time: tau_x = pi / omega_x, contact duration (docs/model.md A20) [s].
    omega_x, delta_x: normal damped frequency (78) [1/s] and damping factor (43) [1/s]. omega_s,
    delta_s: tangential damped frequency (82) [1/s] and damping factor [1/s].
    v_normal_exit: k_x V0x, rebound normal speed [m/s].
    v_tangential_exit: y'(tau_x), tangential exit velocity of the centre of mass, Eq. (72),
        docs/model.md A16 [m/s].
    spin_exit: y_phi'(tau_x) / R, exit spin, Eq. (74) [rad/s].
    friction_required: the smallest Coulomb coefficient mu [-] at which the method's no-slip
        solution does not
        slide: the largest |F_t| / F_n over the contact up to the instant in restitution where the
            normal
        force has fallen to 1/4 of its value at maximum compression (docs/model.md, "Sliding": past
        it F_n -> 0 while F_t does not, so every finite mu slides in a last, short phase, which this
        leaves out). inf where F_n vanishes before F_t (E'' = 0 with G'' > 0); 0 without the
        tangential model.
    sliding: the solution slid before that instant: mu < friction_required for the no-slip methods
        (which then flag Status.SLIDING), a slip phase of the stick-slip integration for
        ``Numerical`` [bool].
    C_x [N/m], B_x [N s/m], C_s [N/m], B_s [N s/m], F_s [N]: equivalent-work constants (31), (32),
    (57),
        (60), (62); A, B, C [m]: coefficients of the tangential solution (66), (67), (69).
    omega_0x, omega_0s [1/s]; P_xm, q_xm [m]; u_xm [m^2/s]: intermediate quantities of Eqs.
    (31)-(62).
    deformation_ratio: x_m / R [-]. small_deformation: x_m / R <= 0.1, the paper's small-strain
        premise.
    omega_eval: the frequency at which the moduli were evaluated [rad/s]: for a rate-dependent
        material model, the self-consistent omega* = omega_x(model.at(omega*)) (Eq. 78,
        ``viscoimpact_jax._rate``); for a constant ``Material``, omega_x itself.
    valid: the inputs lie in the model's domain. status: a ``Status`` code (int).
    Fields a method does not compute are NaN-free fillers (the numerical method fills the
    closed-form constants from the closed form).
    """

    restitution: jax.Array
    max_compression: jax.Array
    compression_time: jax.Array
    contact_time: jax.Array
    omega_x: jax.Array
    delta_x: jax.Array
    omega_s: jax.Array
    delta_s: jax.Array
    v_normal_exit: jax.Array
    v_tangential_exit: jax.Array
    spin_exit: jax.Array
    friction_required: jax.Array
    sliding: jax.Array
    C_x: jax.Array
    B_x: jax.Array
    C_s: jax.Array
    B_s: jax.Array
    F_s: jax.Array
    A: jax.Array
    B: jax.Array
    C: jax.Array
    omega_0x: jax.Array
    omega_0s: jax.Array
    P_xm: jax.Array
    q_xm: jax.Array
    u_xm: jax.Array
    deformation_ratio: jax.Array
    small_deformation: jax.Array
    omega_eval: jax.Array
    valid: jax.Array
    status: jax.Array


@_pytree
class Trajectory:
    """Displacements [m] and velocities [m/s] of the centre of mass at the requested times.

    x: normal approach (34); y_s: direct-shear displacement (69); y_phi: rolling displacement (73);
    y = y_s + y_phi: total tangential displacement (71). ``*_dot`` are the time derivatives (35),
    (70), (74), (72). valid / status as in ``Rebound``.
    """

    t: jax.Array
    x: jax.Array
    x_dot: jax.Array
    y: jax.Array
    y_dot: jax.Array
    y_s: jax.Array
    y_s_dot: jax.Array
    y_phi: jax.Array
    y_phi_dot: jax.Array
    valid: jax.Array
    status: jax.Array


REBOUND_FIELDS = tuple(f.name for f in dataclasses.fields(Rebound))
# Rebound fields taken from the tangential solution (0 when the tangential model is skipped), and
# with the exit velocities all fields that need the tangential model (Eqs. 45-74)
TANGENTIAL_CONSTANTS = (
    "omega_s",
    "delta_s",
    "C_s",
    "B_s",
    "F_s",
    "A",
    "B",
    "C",
    "omega_0s",
    "P_xm",
    "q_xm",
    "u_xm",
)
TANGENTIAL_FIELDS = TANGENTIAL_CONSTANTS + ("v_tangential_exit", "spin_exit")
