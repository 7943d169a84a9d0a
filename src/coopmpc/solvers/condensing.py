"""The condensed (dense) QP of a Gauss-Newton step, solved by DAQP with a hot start.

The stage-wise QP of :class:`~coopmpc.solvers.sqp.GaussNewtonQP` is, for a step d from w,

    min 1/2 d' H d + grad' d   s.t.  g_E + A_E d = 0  (the gaps and the initial-state rows),
                                     lbg_I - g_I <= A_I d <= ubg_I - g_I,  lbw - w <= d <= ubw - w.

Condensing eliminates the states: ordered ``[x_0 rows, gap_0, ..., gap_{N-1}]`` against the
states ``[x_0, ..., x_N]``, the equality rows' state block L = A_E,x is lower triangular
with a unit diagonal (a gap ``x_{k+1} - F(x_k, u_k)`` has the identity on x_{k+1}), so

    d_x = L^-1 (-A_E,u d_u + [e; -g_gaps]),   e = x(t_i) - x_0 (the measurement's offset),

and d = Z d_u + z_0 + Z_e e. The dense QP in the N nu inputs d_u,

    min 1/2 d_u' (Z' H Z) d_u + (f_0 + F_e e)' d_u
    s.t. lbg_I - g_I - o_0 - O_e e <= (A_I Z) d_u <= ubg_I - g_I - o_0 - O_e e,  input bounds,

with f_0 = Z'(H z_0 + grad), F_e = Z' H Z_e, o_0 = A_I z_0, O_e = A_I Z_e, has a Hessian and a
constraint matrix that do not depend on the measurement. :meth:`CondensedQP.condense` forms
them (the preparation phase of ``rti``: no measurement needed) and hands them to DAQP, a
dual active-set solver whose workspace starts from the last solve's active set;
:meth:`CondensedQP.solve` then only forms the two vectors that do (``F_e e``, ``O_e e``) and
solves (the feedback). The states' multipliers come back from L' lam = -(H d + grad + A_I'
lam_I) on the state columns. The work of condensing grows with the cube of the horizon
(HPIPM's Riccati recursion with its length), so long horizons stay with HPIPM
(``qp: auto``, docs/solvers.md).
"""

from __future__ import annotations

from functools import cache

import daqp
import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.lapack import dtrtrs
from threadpoolctl import ThreadpoolController

from coopmpc.ocp import OcpLayout

#: DAQP's exit flags (its documentation), for a QP step's status
DAQP_STATUS = {
    1: "optimal",
    2: "soft optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "initial working set overdetermined",
}


def _status(flag: int) -> str:
    """The meaning of a DAQP exit flag."""
    return DAQP_STATUS.get(flag, f"exit flag {flag}")


#: what DAQP takes as an absent bound
DAQP_INF = 1e30


@cache
def _blas() -> ThreadpoolController:
    """The process's BLAS libraries (found once): condensing runs them on one thread. Its
    products are small, and OpenBLAS's threads cost more than they give there: paper-2's
    condensing took 5-8 ms with two threads on a loaded 2-core machine, 1 ms with one."""
    return ThreadpoolController()


class CondensedQP:
    """The Gauss-Newton QP condensed onto the inputs, and its DAQP workspace.

    ``layout``: the OCP's stage-wise layout (no slacks); ``equality``: which rows of g are the
    gaps and the initial-state rows; ``x0_rows``: where the latter sit; ``pattern``: the rows and
    columns of the constraint Jacobian's structural nonzeros.

    The stage structure is used where it pays: the inequality rows are grouped by the span
    of columns they touch (a stage's rows touch its own x_k and u_k only), so that their
    products with the condensing matrices take those columns alone; the cost Hessian (a
    diagonal with P's block at x_N) multiplies as that diagonal and block; and L^-1 is formed on
    the measurement's columns only, the multipliers coming from a triangular solve with L'.
    """

    def __init__(
        self, layout: OcpLayout, equality: np.ndarray, x0_rows: slice, pattern: tuple[np.ndarray, np.ndarray]
    ) -> None:
        nx, N = layout.nx, layout.N
        self.x_cols = np.concatenate([np.arange(layout.nw)[layout.x_index(k)] for k in range(N + 1)])
        self.u_cols = np.concatenate([np.arange(layout.nw)[layout.u_index(k)] for k in range(N)])
        eq_rows = np.flatnonzero(equality)
        x0 = np.arange(x0_rows.start, x0_rows.stop)
        gaps = eq_rows[~np.isin(eq_rows, x0)]
        if len(gaps) != N * nx or len(x0) != nx:
            raise ValueError(f"condensing needs {N} gaps and one initial state of {nx} rows each")
        self.eq_rows = np.concatenate([x0, gaps])  # against x_0, ..., x_N: L lower triangular
        self.ineq_rows = np.flatnonzero(~np.asarray(equality, bool))
        self.blocks = _column_spans(self.ineq_rows, *pattern)
        self.nx, self.nU = nx, len(self.u_cols)
        self.model: daqp.Model | None = None
        self._key: tuple | None = None  # the linearisation the workspace holds (kept alive)
        self._hessian: tuple | None = None  # (H, reg, :meth:`_hessian_parts`)
        self._checked = False  # whether the equality rows' structure was checked
        self.failure = ""  # why the last condense failed

    def condense(
        self, w: np.ndarray, g: np.ndarray, A: np.ndarray, grad: np.ndarray, H: np.ndarray, reg: float
    ) -> bool:
        """Condense the QP linearised at w (g, the dense A, grad; Hessian H + reg I) and load its
        Hessian and constraint matrix into DAQP; nothing of it depends on the initial state's
        offset. False (nothing loaded, :attr:`failure` says why) for a non-finite A or one whose
        condensed Hessian DAQP cannot factorise. The linearisation is held, so that condensing
        the same one again is free (the feedback of a prepared sample)."""
        held = self._key
        same = held is not None and held[3] == reg
        if same and all(a is b for a, b in zip(held[:3], (A, grad, H), strict=True)):
            return True
        self._key = None
        if not np.all(np.isfinite(A)):
            self.failure = "non-finite linearisation"
            return False
        with _blas().limit(limits=1, user_api="blas"):
            flag = self._condense(w, g, A, grad, H, reg)
        if flag < 0:
            # a linearisation near a singularity (Jacobian entries of 1e12 on a random paper-2
            # scene): the condensed Hessian's factorisation fails; a failed step, and a fresh
            # workspace for the next
            self.model = None
            self.failure = f"condensed QP ill-conditioned (DAQP set-up: exit flag {flag})"
            return False
        self._key = (A, grad, H, reg)
        return True

    def _hessian_parts(self, H: np.ndarray, reg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H + reg I as its diagonal and the block on the entries it couples (``coupled``: every
        index with an off-diagonal nonzero; the cost's is P's block at x_N), formed again only
        when H or reg changes: ``(diagonal, coupled, block)``."""
        held = self._hessian
        if held is None or held[0] is not H or held[1] != reg:
            Hn = H + reg * np.eye(len(H))
            off = Hn - np.diag(np.diag(Hn))
            coupled = np.flatnonzero(np.any(off != 0.0, axis=0) | np.any(off != 0.0, axis=1))
            held = self._hessian = (H, reg, (np.diag(Hn).copy(), coupled, Hn[np.ix_(coupled, coupled)]))
        return held[2]

    def _hessian_times(self, V: np.ndarray) -> np.ndarray:
        """(H + reg I) V for the Hessian of the last condense (V a vector or columns)."""
        diagonal, coupled, block = self._hessian[2]
        out = diagonal[:, None] * V if V.ndim == 2 else diagonal * V
        out[coupled] = block @ V[coupled]
        return out

    def _condense(
        self, w: np.ndarray, g: np.ndarray, A: np.ndarray, grad: np.ndarray, H: np.ndarray, reg: float
    ) -> int:
        """The condensed QP into DAQP's workspace; DAQP's exit flag of its set-up."""
        self._hessian_parts(H, reg)
        xc, uc, nx, nU = self.x_cols, self.u_cols, self.nx, self.nU
        E = A[self.eq_rows]
        L = E[:, xc]
        if not self._checked:
            if not (np.all(np.diag(L) == 1.0) and not np.any(np.triu(L, 1))):
                raise ValueError("condensing needs the gaps x_{k+1} - F(x_k, u_k), stage by stage")
            self._checked = True
        # the columns [d_u | the gaps | e]: L^-1 on them alone (L' is solved for the multipliers)
        rhs = np.zeros((len(xc), nU + 1 + nx))
        rhs[:, :nU] = -E[:, uc]
        rhs[nx:, nU] = -g[self.eq_rows[nx:]]  # the gaps; the x_0 rows wait for e
        rhs[:nx, nU + 1 :] = np.eye(nx)  # e enters through the x_0 rows
        S = solve_triangular(L, rhs, lower=True, unit_diagonal=True, check_finite=False)
        self.L = L
        # d = Z d_u + z0 + Ze e, the three side by side
        Zall = np.zeros((len(w), nU + 1 + nx))
        Zall[xc] = S
        Zall[uc, np.arange(nU)] = 1.0
        Z, z0, Ze = Zall[:, :nU], Zall[:, nU], Zall[:, nU + 1 :]
        HZ = self._hessian_times(Zall)
        self.grad = grad
        self.Hd = Z.T @ HZ[:, :nU]
        self.f0 = Z.T @ (HZ[:, nU] + grad)
        self.Fe = HZ[:, :nU].T @ Ze
        # the inequality rows, a group of rows on its span of columns at a time
        GA = np.empty((len(self.ineq_rows), nU + 1 + nx))
        for index, rows, span in self.blocks:
            GA[index] = A[rows, span] @ Zall[span]
        self.G = GA[:, :nU]
        self.o0 = GA[:, nU] + g[self.ineq_rows]
        self.Oe = GA[:, nU + 1 :]
        self.Z, self.z0, self.Ze, self.A = Z, z0, Ze, A
        if self.model is None:
            self.model = daqp.Model()
            free = np.full(self.nU + len(self.ineq_rows), DAQP_INF)  # bounds come with each solve
            return int(self.model.setup(self.Hd, self.f0, self.G, free, -free)[0])
        return int(self.model.update(H=self.Hd, A=self.G))

    def solve(
        self,
        w: np.ndarray,
        e: np.ndarray,
        lbg: np.ndarray,
        ubg: np.ndarray,
        lbw: np.ndarray,
        ubw: np.ndarray,
        multipliers: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, int, str]:
        """The condensed QP's step for the initial-state offset e = x(t_i) - x_0, within the
        bounds given now: (d, lam_g, lam_x, DAQP's exit flag, its status), the multipliers in
        CasADi's signs and in HPIPM's form (the initial state's on x_0's bounds); without
        ``multipliers`` they are not formed (None: a step nobody asks them of, as ``rti``'s)."""
        uc, ineq = self.u_cols, self.ineq_rows
        o = self.o0 + self.Oe @ e
        upper = np.concatenate([ubw[uc] - w[uc], ubg[ineq] - o])
        lower = np.concatenate([lbw[uc] - w[uc], lbg[ineq] - o])
        np.clip(upper, -DAQP_INF, DAQP_INF, out=upper)
        np.clip(lower, -DAQP_INF, DAQP_INF, out=lower)
        model = self.model
        flag = model.update(f=self.f0 + self.Fe @ e, bupper=upper, blower=lower)
        if flag < 0:  # bounds that cross (DAQP checks them here)
            lam = (np.zeros(len(lbg)), np.zeros(len(w))) if multipliers else (None, None)
            return np.zeros(len(w)), *lam, int(flag), _status(int(flag))
        du, _, flag, info = model.solve()
        du = np.asarray(du, float)
        d = self.Z @ du + self.z0 + self.Ze @ e
        if not multipliers:
            return d, None, None, int(flag), _status(int(flag))
        lam = np.asarray(info["lam"], float)
        lam_I = lam[self.nU :]
        lam_g = np.zeros(len(lbg))
        lam_g[ineq] = lam_I
        lam_x = np.zeros(len(w))
        lam_x[uc] = lam[: self.nU]
        # stationarity on the states: L' lam_E = -(H d + grad + A_I' lam_I + lam_x)_x
        r = self._hessian_times(d) + self.grad + self.A.T @ lam_g  # lam_g: on the rows of I so far
        # L' y = -r_x by LAPACK directly (L, taken by columns, is column-major: no copy)
        lam_E, _ = dtrtrs(self.L, r[self.x_cols], lower=1, trans=1, unitdiag=1)
        lam_E = -lam_E
        lam_x[self.x_cols[: self.nx]] = lam_E[: self.nx]  # the x_0 rows as x_0's bounds
        lam_g[self.eq_rows[self.nx :]] = lam_E[self.nx :]
        return d, lam_g, lam_x, int(flag), _status(int(flag))


def _column_spans(
    rows: np.ndarray, pattern_rows: np.ndarray, pattern_cols: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray, slice]]:
    """The rows grouped by the span of columns their structural nonzeros take (``pattern``:
    rows and columns of the nonzeros), overlapping spans merged into one (a stage's rows
    become one group on its x_k and u_k): ``(positions in rows, the rows, the columns' slice)``
    per group, in the order of the columns. A row without nonzeros joins the first group
    (its products are zero either way)."""
    size = int(max(rows.max(initial=-1), pattern_rows.max(initial=-1))) + 1
    lo, hi = np.full(size, np.iinfo(int).max), np.full(size, -1)
    np.minimum.at(lo, pattern_rows, pattern_cols)
    np.maximum.at(hi, pattern_rows, pattern_cols)
    spans: list[list[int]] = []  # merged [start, stop) of the rows' spans, by start
    for start, stop in sorted({(int(lo[r]), int(hi[r]) + 1) for r in rows if hi[r] >= 0}):
        if spans and start < spans[-1][1]:
            spans[-1][1] = max(spans[-1][1], stop)
        else:
            spans.append([start, stop])
    starts = np.array([a for a, _ in spans] or [0])
    group = np.where(hi[rows] >= 0, np.searchsorted(starts, lo[rows], side="right") - 1, 0)
    out = []
    for k, (start, stop) in enumerate(spans or [[0, 0]]):
        index = np.flatnonzero(group == k)
        out.append((index, rows[index], slice(start, stop)))
    return out
