"""Online estimation of what the model gets wrong about the load: an extended Kalman filter
on the object's parameters (eq. D15 of docs/model.md).

The controller measures the whole state (the object's pose and velocity, every joint), so
what its model does not know sits in the object's parameters theta
(:data:`~coopmpc.object.OBJECT_PARAMETERS`): the mass, the centre of mass and a constant
external wrench (a push, an unmodelled load, and in effect every other force the model
misses, lumped on the object). The filter's state is the vector pi of the estimated
entries of theta, a random walk, observed through the model's own one-sample prediction:

    pi_{k+1} = pi_k + w_k,                       w_k ~ N(0, W h)
    y_{k+1}  = F(y_k, u_k, theta(pi_k)) + nu_k,  nu_k ~ N(0, V)

with F the OCP's RK4 step over one sample, y the measured states and u the input the
controller applied. One update per sample:

    P-  = P + W h,   pi_0 = pi-  (the estimate before this sample)
    for j = 0, 1, 2 (iterated EKF: relinearised at the updated estimate):
      H   = dF/dtheta (y_k, u_k, theta(pi_j)) T   (T picks the estimated entries)
      e   = y_{k+1} - F(y_k, u_k, theta(pi_j)) - H (pi- - pi_j)
      K   = P- H^T (H P- H^T + V)^-1,   pi_{j+1} = pi- + K e
    P <- (I - K H) P- (I - K H)^T + K V K^T   (Joseph form)

``V = (2 sigma^2 + sigma_model^2) I``: the noise sigma of y_{k+1} and that of y_k, which
reaches y_{k+1} through dF/dy (close to the identity over one sample), and a floor for
what no parameter explains (the plant's integration against RK4's). Why this filter and
not one on the augmented state [x; pi] or a moving-horizon estimator: the state is
measured, so filtering it buys nothing the controller needs, while the Jacobian here has
as many columns as estimated parameters (1 to 10) instead of nx + those; a moving-horizon
estimator would cost an NLP per sample for the same random-walk model.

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

from coopmpc.object import OBJECT_PARAMETERS
from coopmpc.ocp import OptimalControlProblem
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

    The update is iterated (``ITERATIONS`` relinearisations at the updated estimate, a
    Gauss-Newton step each on the sample's maximum a posteriori problem): the model is
    nonlinear in the mass (the mass matrix is inverted), and the first samples move the
    estimate far from where the prior linearised it; one linearisation then left the
    filter overconfident (errors of six standard deviations on paper-1)."""

    ITERATIONS = 3

    def __init__(self, ocp: OptimalControlProblem, settings: EstimatorSettings | None = None) -> None:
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
        self.P = np.diag(np.square(std))
        self.W = np.diag(np.square(walk))
        nx = system.nx
        self.V = (2 * settings.measurement_noise**2 + settings.model_noise**2) * np.eye(nx)
        x, u, th = ca.SX.sym("x", nx), ca.SX.sym("u", system.nu), ca.SX.sym("theta", len(theta0))
        x_next = ocp.F(x, u, th)[0]
        self._predict = ca.Function(
            "load_estimator_prediction", [x, u, th], [x_next, ca.jacobian(x_next, th)[:, self.index.tolist()]]
        )
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def estimate(self) -> np.ndarray:
        """The estimated entries of theta (in the order of :attr:`names`)."""
        return self.theta[self.index].copy()

    @property
    def std(self) -> np.ndarray:
        """Their standard deviations (the square roots of the covariance's diagonal)."""
        return np.sqrt(np.clip(np.diag(self.P), 0.0, None))

    def observe(self, y: np.ndarray) -> np.ndarray:
        """Take the measured state of this sample (after the input given to :meth:`applied` at
        the last one); return theta with the updated estimates."""
        if self._last is None:
            return self.theta.copy()
        y_prev, u_prev = self._last
        y = np.asarray(y, float)
        P = self.P + self.W * self.ocp.h
        prior = self.theta[self.index].copy()
        theta = self.theta.copy()
        for _ in range(self.ITERATIONS):  # iterated EKF: relinearise at the updated estimate
            pred, H = (np.asarray(a) for a in self._predict(y_prev, u_prev, theta))
            e = y - pred.ravel() - H @ (prior - theta[self.index])
            if not (np.all(np.isfinite(e)) and np.all(np.isfinite(H))):
                return self.theta.copy()  # a model evaluated where it is singular: keep the estimate
            K = np.linalg.solve(H @ P @ H.T + self.V, H @ P).T
            theta[self.index] = prior + K @ e
            theta[0] = max(theta[0], 1e-3 * float(self.ocp.system.theta_nominal[0]))
        I_KH = np.eye(len(prior)) - K @ H
        self.P = I_KH @ P @ I_KH.T + K @ self.V @ K.T
        self.theta = theta
        return self.theta.copy()

    def applied(self, y: np.ndarray, u: np.ndarray) -> None:
        """The state measured at this sample and the input applied from it."""
        self._last = (np.array(y, float), np.array(u, float))
