"""Online estimation of what the model gets wrong about the load: an extended Kalman filter
on the measured state and the object's parameters (eq. D15 of docs/model.md).

The controller measures the whole state (the object's pose and velocity, every joint), so
what its model does not know sits in the object's parameters theta
(:data:`~coopmpc.object.OBJECT_PARAMETERS`): the mass, the centre of mass and a constant
external wrench (a push, an unmodelled load, and in effect every other force the model
misses, lumped on the object). The filter's state is z = [x; pi]: the state and the
vector pi of the estimated entries of theta, a random walk, with the OCP's own
one-sample RK4 step F as the model and the noisy measurement y of the whole state:

    x_{k+1}  = F(x_k, u_k, theta(pi_k)) + q_k,   q_k ~ N(0, Q),  Q = sigma_m^2 I
    pi_{k+1} = pi_k + w_k,                        w_k ~ N(0, W h)
    y_k      = x_k + nu_k,                        nu_k ~ N(0, R),  R = sigma^2 I

with u the input the controller applied and sigma_m a floor for what no parameter
explains (the plant's integration against RK4's). One update per sample, iterated:
with the prior zbar = [x_k; pi_k] and its covariance P (pi's block grown by W h),

    zeta_0 = zbar
    for j = 0, 1, 2 (relinearised at the updated estimate of [x_k; pi_k]):
      H = [dF/dx, dF/dtheta T] (zeta_j)          (T picks the estimated entries)
      e = y_{k+1} - F(zeta_j) - H (zbar - zeta_j)
      S = H P H^T + Q + R,   K = P H^T S^-1,   zeta_{j+1} = zbar + K e
    then, linearised at the last zeta: the prediction of z_{k+1} (mean y_{k+1} - e and
    covariance A P A^T + diag(Q, 0), A = [H; 0 I]) updated by y_{k+1} (Joseph form).

Why the state is filtered although it is measured: the noise of one measurement enters
two consecutive one-step predictions, with opposite signs, so the errors of a filter
that takes y_k as exact are correlated from sample to sample; treating them as
independent throws away most of what the velocities say about an acceleration over
many samples (the sum of the velocity changes is measured to sigma, not to sigma times
the square root of their number). The filtered state is the estimator's own: the
controller still gets the measurement. A moving-horizon estimator would cost an NLP
per sample for the same random-walk model.

What is observable: a wrench component acts on the object only in the task's directions
(the others are not estimated); the mass is told apart from a vertical force only while
the object accelerates (m a against a constant force), so at rest the filter leaves their
sum to the one with the larger random walk (the wrench), which is what the controller
needs to hold the object there.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from coopmpc.codegen import NumpyCall, compile_functions
from coopmpc.object import OBJECT_PARAMETERS
from coopmpc.ocp import OptimalControlProblem, rk4_step
from coopmpc.system import POSE_COORDS

#: The parameter groups a filter can estimate, by their entries of theta.
GROUPS = {
    "mass": ("mass",),
    "com": ("com_x", "com_y", "com_z"),
    "wrench": tuple(f"wrench_{c}" for c in ("fx", "fy", "fz", "mx", "my", "mz")),
}


@dataclass(frozen=True)
class EstimatorSettings:
    """What to estimate and how uncertain it is (scenario ``controller.estimator``).

    ``mass_std`` is relative to the nominal mass, ``wrench_std`` to the object's weight,
    ``com_std`` in metres; ``*_walk`` are the random walks' standard deviations per square
    root of a second in the same units; ``measurement_noise`` is the standard deviation
    of every measured state the filter assumes, ``model_noise`` the floor for what no
    parameter explains."""

    parameters: tuple[str, ...] = ("mass", "wrench")
    mass_std: float = 0.5
    com_std: float = 0.1
    wrench_std: float = 0.1
    mass_walk: float = 0.01
    com_walk: float = 0.001
    wrench_walk: float = 0.02
    measurement_noise: float = 1e-3
    model_noise: float = 1e-5


class LoadEstimator:
    """The extended Kalman filter of the module docstring, for one OCP's model.

    The update is iterated (``ITERATIONS`` linearisations at the updated estimate of the
    last sample's state and parameters, a Gauss-Newton step each on the sample's maximum a
    posteriori problem): the model is
    nonlinear in the mass (the mass matrix is inverted), and the first samples move the
    estimate far from where the prior linearised it; one linearisation then left the
    filter overconfident (errors of six standard deviations on paper-1).

    ``compile``: the filter's one-step prediction and its Jacobian compiled to C (as the
    back-ends compile theirs; in the background unless ``wait_for_compiler``): in CasADi's
    virtual machine its three evaluations per sample made the feedback 5-10 ms."""

    ITERATIONS = 3

    def __init__(
        self,
        ocp: OptimalControlProblem,
        settings: EstimatorSettings | None = None,
        compile: bool = False,
        wait_for_compiler: bool = False,
    ) -> None:
        settings = settings or EstimatorSettings()
        self.ocp, self.settings = ocp, settings
        system = ocp.system
        unknown = [g for g in settings.parameters if g not in GROUPS]
        if unknown:
            raise ValueError(f"estimator parameters {unknown} unknown; choose from {list(GROUPS)}")
        # the wrench only where it moves the object: the task's directions
        outside = {w for w, c in zip(GROUPS["wrench"], POSE_COORDS, strict=True) if c not in system.task}
        self.names = names = [n for g in settings.parameters for n in GROUPS[g] if n not in outside]
        self.index = np.array([OBJECT_PARAMETERS.index(n) for n in names], int)
        theta0 = np.asarray(ocp.situation.theta, float)
        mass, weight = float(theta0[0]), float(theta0[0] * np.linalg.norm(system.object.gravity))
        scale = {"mass": mass, "com": 1.0, "wrench": max(weight, 1e-9)}
        std, walk = [], []
        for n in names:
            group = next(g for g, members in GROUPS.items() if n in members)
            std.append(getattr(settings, f"{group}_std") * scale[group])
            walk.append(getattr(settings, f"{group}_walk") * scale[group])
        self.theta = theta0.copy()
        self.W = np.diag(np.square(walk))
        nx = system.nx
        self.R = settings.measurement_noise**2 * np.eye(nx)
        self.Q = settings.model_noise**2 * np.eye(nx)
        self.P0 = np.diag(np.square(std))  # the parameters' prior
        self.P: np.ndarray | None = None  # of [x; pi], from the first measurement on
        # f called (MX): the derivatives go through f's own Jacobian (system.dynamics_jacobian)
        F = rk4_step(system.f_param, ocp.h, ocp.config.rk_substeps, ca.MX)
        x, u, th = ca.MX.sym("x", nx), ca.MX.sym("u", system.nu), ca.MX.sym("theta", len(theta0))
        x_next = F(x, u, th)[0]
        jac_theta = ca.jacobian(x_next, th)[:, self.index.tolist()]
        predict = ca.Function(
            "load_estimator_prediction", [x, u, th], [x_next, ca.horzcat(ca.jacobian(x_next, x), jac_theta)]
        )
        if compile:  # the filter in CasADi's virtual machine until it is built, unless waited for
            predict = compile_functions([predict], wait_for_compiler)[0]
        self.compiled = (predict,) if compile else ()  # what it compiles
        self._predict = NumpyCall(predict)
        self.x: np.ndarray | None = None  # the filtered state
        self.min_mass = 1e-3 * float(system.theta_nominal[0])  # the estimate never goes below
        self._u: np.ndarray | None = None  # the input applied since

    @property
    def estimate(self) -> np.ndarray:
        """The estimated entries of theta (in the order of :attr:`names`)."""
        return self.theta[self.index].copy()

    @property
    def std(self) -> np.ndarray:
        """Their standard deviations (the square roots of the covariance's diagonal)."""
        P = self.P0 if self.P is None else self.P[self.ocp.system.nx :, self.ocp.system.nx :]
        return np.sqrt(np.clip(np.diag(P), 0.0, None))

    def observe(self, y: np.ndarray) -> np.ndarray:
        """Take the measured state of this sample (after the input given to :meth:`applied` at
        the last one); return theta with the updated estimates."""
        y = np.asarray(y, float)
        nx, n_pi = self.ocp.system.nx, len(self.index)
        if self.P is None:  # the first measurement: the state is known to the noise
            self.x, self.P = (
                y.copy(),
                np.block([[self.R, np.zeros((nx, n_pi))], [np.zeros((n_pi, nx)), self.P0]]),
            )
            return self.theta.copy()
        if self._u is None:
            return self.theta.copy()
        P = self.P.copy()
        P[nx:, nx:] += self.W * self.ocp.h
        prior = np.r_[self.x, self.theta[self.index]]
        zeta, theta = prior.copy(), self.theta.copy()
        for j in range(self.ITERATIONS):  # relinearised at the updated estimate of [x_k; pi]
            theta[self.index] = zeta[nx:]
            theta[0] = max(theta[0], self.min_mass)
            pred, H = self._predict(zeta[:nx], self._u, theta)
            e = y - pred - H @ (prior - zeta)
            if not (np.all(np.isfinite(e)) and np.all(np.isfinite(H))):
                return self.theta.copy()  # a model evaluated where it is singular: keep the estimate
            PHt = P @ H.T
            K = np.linalg.solve(H @ PHt + self.Q + self.R, PHt.T).T
            if j < self.ITERATIONS - 1:
                zeta = prior + K @ e
        # linearised at the last zeta: predict [x_{k+1}; pi], then update by y_{k+1}
        A = np.block([[H], [np.zeros((n_pi, nx)), np.eye(n_pi)]])
        P_pred = A @ P @ A.T
        P_pred[:nx, :nx] += self.Q
        K = np.linalg.solve(P_pred[:nx, :nx] + self.R, P_pred[:nx, :]).T
        z = np.r_[y - e, prior[nx:]] + K @ e
        I_KH = np.eye(nx + n_pi)
        I_KH[:, :nx] -= K
        self.P = I_KH @ P_pred @ I_KH.T + K @ self.R @ K.T
        self.x = z[:nx]
        theta[self.index] = z[nx:]
        theta[0] = max(theta[0], self.min_mass)
        self.theta = theta
        return self.theta.copy()

    def applied(self, y: np.ndarray, u: np.ndarray) -> None:
        """The state measured at this sample and the input applied from it."""
        self._u = np.array(u, float)
