"""Flexible-joint motor-side dynamics with the joint-torque feedback law (Sec. 2.2).

The iiwa has an elastic element (harmonic drive + torque sensor) between each motor and
its link. The thesis models it, after its reference [12], as

    tau_s = K (theta - q)                                                    (2.15)
    D(q) qdd + C(q, qd) qd + g(q) = tau_s + tau_ext                          (2.17a)
    B thetadd + K (theta - q) = tau_m                                  (2.16), (2.17b)

(the text copy prints ``B theta`` in (2.17b); the second derivative is meant, as in
(2.16)), with the measured joint torque tau_s fed back by

    tau_m = tau_d - K_tau (tau_s - tau_d) - eps D_tau d(tau_s)/dt            (2.18)

so that the slow (link) subsystem behaves like the rigid robot with a larger inertia

    (D(q) + (E + K_tau)^-1 B) qdd + C(q, qd) qd + g(q) = tau_d.               (2.19)

``FlexibleJoints`` is the motor side (theta, thetad per joint) plus (2.18) as a pure,
steppable model. The link side stays with whoever integrates (2.17a) (PyBullet in the
simulation, a rigid-body integrator in the tests): every physics step they pass the
link state (q, qd) and the desired torque tau_d, and get back the spring torque tau_s
to apply to the links (it is also the "measured joint torque" of the real robot).

Integration (per joint; K, B, K_tau, D_tau are diagonal so the motor side decouples).
With e = theta - q and the link assumed to move at constant velocity qd during the
step (the same zero-order hold the link integrator applies to tau_s), (2.16) with
(2.18) inserted and d(tau_s)/dt = K (thetad - qd) is the linear oscillator

    B e'' + eps D_tau K e' + (E + K_tau) K e = (E + K_tau) tau_d,

whose equilibrium is e = K^-1 tau_d. It is advanced with its exact discretisation
(the 2x2 matrix exponential, cached per dt), so the stiff motor side is stable for any
dt; only the explicit link/motor coupling limits dt, and at dt = 1 ms that coupling has
spectral radius < 1 for all 7 joints (checked in tests/test_sim_flexible.py, where the
slowest-decaying mode of the coupled discrete loop is computed at several poses: <= 0.988
with the computed-torque loop on top). The coupled loop loses stability near dt = 2 ms
at some poses: do not run this model with a coarser physics step.

Values the thesis does not give (CHOSEN):

* Joint stiffness K (``JOINT_STIFFNESS``): torque sensors and harmonic drives are sized
  by the joint's rated torque, so we take K proportional to it, with the same deflection
  of 1 deg at the rated torque of every joint: K_i = tau_rated,i / deg2rad(1), tau_rated
  = (320, 320, 176, 176, 110, 40, 40) N m (Table A.8 before its factor 0.4), rounded:
  K = (18000, 18000, 10000, 10000, 6300, 2300, 2300) N m/rad. This is of the order of
  10^4 N m/rad quoted for the iiwa / DLR LWR joints (proximal joints), softer at the
  wrist. With these K the printed D_tau gives nearly the same damping ratio on every
  joint (see below), which supports the choice.
* eps (``EPS``): a scalar multiplying D_tau [s] in (2.18); the thesis calls it the
  singular-perturbation parameter and gives no value. The fast torque loop with the
  link held is B e'' + eps D_tau K e' + (1 + K_tau) K e = ..., damping ratio
  zeta_i = eps D_tau,i sqrt(K_i) / (2 sqrt(B_i (1 + K_tau,i))). With eps = 1 all seven
  zeta_i lie in 0.14..0.19 (lightly damped 14-21 Hz ringing); we choose eps = 5, which
  gives zeta_i = 0.68..0.93: well damped (step overshoot about 5 % at most), and the
  slowest fast pole is still >= 60 rad/s, above the 35 rad/s of the computed-torque
  loop (K0 = 1200).
* d(tau_s)/dt is the exact derivative K (thetad - qd) of the model (the real robot
  forms it with a differentiating filter; we take the ideal filter).

Motor-side friction (issue 13, optional ``friction``): B thetadd + K (theta - q) =
tau_m - tau_f(thetad), tau_f of ``models.realism.robot.JointFriction`` evaluated at the
motor velocity at the start of the step and held over it (explicit; dt f'(0) / B <= 0.05
for the profile's values, ``services.sim.friction``). With (2.18) inserted it shifts the
oscillator's equilibrium to e = K^-1 (tau_d - tau_f / (E + K_tau)): the torque loop
rejects motor friction by the factor E + K_tau.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from models.checks import finite_vector
from models.params import ARM_CONTROL
from models.realism.robot import JointFriction

N_JOINTS = 7

# CHOSEN: joint stiffness [N m/rad], see module docstring.
JOINT_STIFFNESS: tuple[float, ...] = (18000.0, 18000.0, 10000.0, 10000.0, 6300.0, 2300.0, 2300.0)
# CHOSEN: singular-perturbation scale of the torque-derivative feedback in (2.18) [-].
EPS: float = 5.0


class FlexibleJointError(ValueError):
    """Bad input to the flexible-joint model (wrong shape, not finite, dt <= 0)."""


def _vec(x: np.ndarray | list[float] | tuple[float, ...], name: str) -> np.ndarray:
    return finite_vector(x, N_JOINTS, name, FlexibleJointError)


def _positive(x: np.ndarray | list[float] | tuple[float, ...], name: str) -> np.ndarray:
    v = _vec(x, name)
    if np.any(v <= 0.0):
        raise FlexibleJointError(f"{name} must be > 0, got {v}")
    return v


@dataclass
class FlexibleJoints:
    """Motor side (2.16) of the 7 flexible joints under the torque loop (2.18), SI units.

    Args (all per joint, diagonal matrices as 7-vectors):
        stiffness: K of (2.15) [N m/rad].
        rotor_inertia: B of (2.16) [kg m^2] (Table A.6).
        k_tau: K_tau of (2.18) [-] (Table A.6).
        d_tau: D_tau of (2.18) [s] (Table A.6).
        eps: the scalar eps of (2.18) [-].

    Use: ``reset(q)`` once, then every physics step ``tau_s = step(q, qd, tau_d, dt)``
    and apply ``tau_s`` to the links for that step.
    """

    stiffness: np.ndarray = field(default_factory=lambda: np.asarray(JOINT_STIFFNESS))
    rotor_inertia: np.ndarray = field(
        default_factory=lambda: np.asarray(ARM_CONTROL.rotor_inertia_b)
    )
    k_tau: np.ndarray = field(default_factory=lambda: np.asarray(ARM_CONTROL.k_tau))
    d_tau: np.ndarray = field(default_factory=lambda: np.asarray(ARM_CONTROL.d_tau))
    eps: float = EPS
    friction: JointFriction | None = None  # motor-side friction (module docstring)
    theta: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))  # [rad]
    theta_dot: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))  # [rad/s]
    tau_s: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))  # last (2.15)
    tau_m: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))  # last (2.18)
    tau_friction: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))  # last
    _cache: dict[float, np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.stiffness = _positive(self.stiffness, "stiffness")
        self.rotor_inertia = _positive(self.rotor_inertia, "rotor_inertia")
        self.k_tau = _vec(self.k_tau, "k_tau")
        self.d_tau = _vec(self.d_tau, "d_tau")
        if np.any(self.k_tau <= -1.0) or np.any(self.d_tau < 0.0):
            raise FlexibleJointError("need K_tau > -1 and D_tau >= 0 for a stable torque loop")
        if not (np.isfinite(self.eps) and self.eps >= 0.0):
            raise FlexibleJointError(f"eps must be finite and >= 0, got {self.eps}")
        self.theta = _vec(self.theta, "theta")
        self.theta_dot = _vec(self.theta_dot, "theta_dot")

    # ---------------------------------------------------------------- properties
    @property
    def modified_inertia(self) -> np.ndarray:
        """(E + K_tau)^-1 B of (2.19), the inertia the torque loop adds to D(q) [kg m^2]."""
        return self.rotor_inertia / (1.0 + self.k_tau)

    def damping_ratio(self) -> np.ndarray:
        """Damping ratio of the torque loop with the link held still (see module doc)."""
        k_eff = (1.0 + self.k_tau) * self.stiffness
        c = self.eps * self.d_tau * self.stiffness
        return c / (2.0 * np.sqrt(self.rotor_inertia * k_eff))

    def deflection(self) -> np.ndarray:
        """theta - q of the last step's link position [rad] (= K^-1 tau_s)."""
        return self.tau_s / self.stiffness

    # ------------------------------------------------------------------- stepping
    def reset(
        self,
        q: np.ndarray | list[float],
        tau_s: np.ndarray | list[float] | None = None,
        qd: np.ndarray | list[float] | None = None,
    ) -> None:
        """Start at link position ``q`` [rad], motors at rest relative to the links.

        theta = q + K^-1 tau_s (the static deflection that already carries ``tau_s``,
        e.g. g(q) to start in equilibrium; default 0), thetad = qd (default 0).
        """
        q = _vec(q, "q")
        t0 = np.zeros(N_JOINTS) if tau_s is None else _vec(tau_s, "tau_s")
        qd0 = np.zeros(N_JOINTS) if qd is None else _vec(qd, "qd")
        self.theta = q + t0 / self.stiffness
        self.theta_dot = qd0.copy()
        self.tau_s = t0.copy()
        self.tau_m = t0.copy()
        self.tau_friction = np.zeros(N_JOINTS)

    def _transition(self, dt: float) -> np.ndarray:
        """Per-joint exact 2x2 transition matrices exp(A dt) of the e-oscillator."""
        key = float(dt)
        ad = self._cache.get(key)
        if ad is None:
            ad = np.empty((N_JOINTS, 2, 2))
            k_eff = (1.0 + self.k_tau) * self.stiffness / self.rotor_inertia
            c_eff = self.eps * self.d_tau * self.stiffness / self.rotor_inertia
            for i in range(N_JOINTS):
                a = np.array([[0.0, 1.0], [-k_eff[i], -c_eff[i]]])
                ad[i] = expm(a * dt)
            self._cache[key] = ad
        return ad

    def step(
        self,
        q: np.ndarray | list[float],
        qd: np.ndarray | list[float],
        tau_d: np.ndarray | list[float],
        dt: float,
    ) -> np.ndarray:
        """Advance the motors by ``dt`` [s]; return tau_s = K (theta - q) (2.15) [N m].

        ``q``, ``qd`` are the link state now [rad, rad/s], ``tau_d`` the desired joint
        torque of the rigid-body controller [N m]. The returned torque belongs to the
        current state (it is what the torque sensors read now) and is the torque to apply
        to the links during the coming step. The motor torque (2.18) of this instant is
        kept in ``tau_m``. The motors are then advanced exactly under (2.16), (2.18)
        with tau_d (and the motor friction, if any, in ``tau_friction``) held and the
        link moving at ``qd`` (module docstring).
        """
        q, qd, tau_d = _vec(q, "q"), _vec(qd, "qd"), _vec(tau_d, "tau_d")
        if not (np.isfinite(dt) and dt > 0.0):
            raise FlexibleJointError(f"dt must be finite and > 0, got {dt}")
        K = self.stiffness
        e = self.theta - q
        e_dot = self.theta_dot - qd
        tau_s = K * e  # (2.15)
        tau_s_dot = K * e_dot
        # (2.18)
        self.tau_m = tau_d - self.k_tau * (tau_s - tau_d) - self.eps * self.d_tau * tau_s_dot
        self.tau_s = tau_s
        # (2.16) with (2.18): exact step of B e'' + c e' + (1 + K_tau) K e = (1 + K_tau) tau_d
        if self.friction is None:
            e_ss = tau_d / K
        else:
            self.tau_friction = self.friction.torque(self.theta_dot)
            e_ss = (tau_d - self.tau_friction / (1.0 + self.k_tau)) / K
        ad = self._transition(dt)
        x = np.stack([e - e_ss, e_dot], axis=1)  # (7, 2)
        x_new = np.einsum("ijk,ik->ij", ad, x)
        self.theta = q + qd * dt + e_ss + x_new[:, 0]
        self.theta_dot = qd + x_new[:, 1]
        return tau_s.copy()
