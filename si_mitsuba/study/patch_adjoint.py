"""The exact derivative of the discrete patch system, by one adjoint linear
solve (the reference of the stochastic adjoint:
:mod:`si_mitsuba.transport.gradients.adjoint`; docs/design.md section 5.13).

The patch system of :mod:`si_mitsuba.study.patch_solve`, per RGB channel,

    (I - diag(rho) F) L = b,        b = emission + rho * F.environment,

``emission = Le + rho E_fs / pi`` (area emission plus the first shot). For a
loss ``l(L)`` with gradient ``g = dl/dL`` (``P x 3``) the adjoint ``mu``
solves ``(I - diag(rho) F)^T mu = g`` (per channel), and

    dl/dLe_i   = mu_i,
    dl/drho_i  = mu_i ((F L)_i + environment_i + E_fs_i / pi).

For a linear loss ``l = g . L`` these are exact derivatives of the discrete
system (``F`` held fixed): :func:`finite_difference` checks them by central
differences of the direct solve.

Usage::

    F = form_factors(scene, atlas, rays_per_patch=1024)
    L, _ = solve_patch_system(F, rho, emission, bound=False)
    d_rho, d_le = patch_derivatives(F, rho, L, g, first_shot=E_fs / np.pi)
"""

from __future__ import annotations

import numpy as np

from .patch_solve import FormFactors, PatchSolveError, solve_patch_system


def adjoint_solution(F: FormFactors, rho: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``mu`` (``P x 3``): the solution of ``(I - diag(rho) F)^T mu = g`` per
    channel, by a dense solve."""
    rho, g = np.asarray(rho, np.float64), np.asarray(g, np.float64)
    if rho.shape != (F.count, 3) or g.shape != (F.count, 3):
        raise PatchSolveError(f"rho and g must be ({F.count}, 3) arrays, got {rho.shape} and {g.shape}")
    Fd = F.dense()
    eye = np.eye(F.count)
    return np.stack([np.linalg.solve((eye - rho[:, c, None] * Fd).T, g[:, c]) for c in range(3)], axis=1)


def patch_derivatives(
    F: FormFactors, rho: np.ndarray, L: np.ndarray, g: np.ndarray, first_shot: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(dl/drho, dl/dLe)`` per patch and channel (module docstring), from
    the solution ``L`` of the system and the loss's gradient ``g``;
    ``first_shot``: ``E_fs / pi`` per patch (``P x 3``), or None."""
    mu = adjoint_solution(F, rho, g)
    gathered = F.matvec(np.asarray(L, np.float64)) + F.environment
    if first_shot is not None:
        gathered = gathered + np.asarray(first_shot, np.float64)
    return mu * gathered, mu


def finite_difference(
    F: FormFactors, rho: np.ndarray, emission: np.ndarray, g: np.ndarray, patches, h: float = 1e-4, which: str = "rho"
) -> np.ndarray:
    """Central differences of ``l = g . L`` (the direct solve) per channel,
    moving ``rho`` (``which="rho"``) or the emission (``"le"``) of
    ``patches`` (an index or mask) by ``+-h`` together: ``(3,)``. The
    emission is held as given when ``rho`` moves (no first shot in it)."""
    out = np.zeros(3)
    for c in range(3):
        values = []
        for sign in (1.0, -1.0):
            r, e = np.array(rho, np.float64), np.array(emission, np.float64)
            (r if which == "rho" else e)[patches, c] += sign * h
            L, _ = solve_patch_system(F, r, e, bound=False)
            values.append(float(np.sum(g * L)))
        out[c] = (values[0] - values[1]) / (2 * h)
    return out
