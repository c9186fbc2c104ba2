"""Interaction matrix, command matrix (weakly seen actuators and waffle handled), best fit.

Weakly seen actuators (design §1 decision): actuators whose interaction-matrix column is
weak (just outside the pupil edge, behind the central obstruction or beside a spider) are
*slaved*: each follows the mean of its well-seen neighbours, c = S c_master. Left free,
they form command directions the WFS hardly measures; a pseudo-inverse then gives them
large gains on noise, and at the faint end photon noise drives them away (a slow runaway a
gain-0.35 integrator cannot see). Slaving removes those directions from the command space
instead of relying on a singular-value cut alone, and keeps the mirror edge continuous.

Waffle: the checkerboard of the Fried geometry produces no mean gradient in any
subaperture; it is projected out of the command space explicitly, then singular values
below sigma_max / max_condition are truncated.

The paper's simulator reconstructs with a plain pseudo-inverse of D instead (every actuator
free, waffle kept): :func:`plain_command_matrix`, the baseline its classical loop is quoted
against (``integrator_paper`` in the figures). On the default system every one of D's 240
singular values is above sigma_max / 310, so that pseudo-inverse inverts all 240 modes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from aocompanion.sim.batching import matmul_right, single_threaded
from aocompanion.sim.config import SystemConfig
from aocompanion.sim.dm import DeformableMirror
from aocompanion.sim.wfs import ShackHartmann


@dataclass(frozen=True)
class Calibration:
    """Calibration products. Units: slopes arcsec, commands nm.

    interaction_matrix D : [n_slopes, n_act]
    command_matrix M : [n_act, n_slopes]
    fit_normal_inverse : [n_act, n_act], (F^T W F + eps)^-1 for the best DM fit
    slaving S : [n_act, n_master]
    weak : [n_act] bool, actuators slaved to neighbours
    singular_values : of the waffle-free, slaved D (descending)
    n_modes_kept : singular values kept in M
    """

    interaction_matrix: torch.Tensor
    command_matrix: torch.Tensor
    fit_normal_inverse: torch.Tensor
    slaving: torch.Tensor
    weak: torch.Tensor
    waffle: torch.Tensor
    singular_values: torch.Tensor
    n_modes_kept: int


def interaction_matrix(wfs: ShackHartmann, dm: DeformableMirror, poke_nm: float,
                       chunk: int = 64) -> torch.Tensor:
    """Noise-free push–pull D [n_slopes, n_act] in arcsec per nm, in batches of actuators."""
    cols = []
    eye = torch.eye(dm.n_act, device=dm.device)
    ones = torch.ones(2 * chunk, device=dm.device)
    for start in range(0, dm.n_act, chunk):  # loop over chunks of pokes (calibration, not a hot path)
        e = eye[start:start + chunk] * poke_nm
        cmd = torch.cat([e, -e])
        s = wfs.measure(dm.surface_nm(cmd), ones[: cmd.shape[0]], None, 0, noise=False)
        k = e.shape[0]
        cols.append(((s[:k] - s[k:]) / (2 * poke_nm)).T)
    return torch.cat(cols, dim=1)


def slaving_matrix(dm: DeformableMirror, weak: torch.Tensor) -> torch.Tensor:
    """S [n_act, n_master]: identity on masters; a slave is the mean of the masters among its
    8 neighbours (or, failing that, of the masters within two actuator pitches)."""
    pos = dm.positions_m.to(weak.device) / dm.cfg.subaperture_m  # in pitches
    masters = (~weak).nonzero().squeeze(-1)
    s = torch.zeros(dm.n_act, masters.numel(), device=weak.device)
    s[masters, torch.arange(masters.numel(), device=weak.device)] = 1.0
    for a in weak.nonzero().squeeze(-1).tolist():
        d = (pos[masters] - pos[a]).abs().amax(-1)
        for radius in (1.01, 2.01, 3.01):
            nb = (d <= radius).nonzero().squeeze(-1)
            if nb.numel():
                s[a, nb] = 1.0 / nb.numel()
                break
    return s


def calibrate(cfg: SystemConfig, wfs: ShackHartmann, dm: DeformableMirror,
              pupil: torch.Tensor) -> Calibration:
    """Build D, M and the best-fit operator for the configured system (single-threaded, so
    the matrices are bit-identical whatever the caller's thread count)."""
    with single_threaded():
        return _calibrate(cfg, wfs, dm, pupil)


def _calibrate(cfg, wfs, dm, pupil) -> Calibration:
    c = cfg.calibration
    if c.wfs_detector_pixels is not None and c.wfs_detector_pixels != cfg.wfs.detector_pixels:
        # D measured with another field than the sensor's (CalibrationConfig.wfs_detector_pixels)
        wfs = ShackHartmann(cfg.with_overrides({"wfs.detector_pixels": c.wfs_detector_pixels}), pupil, wfs.device)
    D = interaction_matrix(wfs, dm, c.poke_nm)
    norms = D.norm(dim=0)
    if cfg.dm.weak_actuators == "slave":
        weak = norms < cfg.dm.weak_threshold * norms.median()
    else:
        weak = torch.zeros(dm.n_act, dtype=torch.bool, device=D.device)
    S = slaving_matrix(dm, weak)
    yx = dm.index // dm.n_axis, dm.index % dm.n_axis
    waffle = ((-1.0) ** (yx[0] + yx[1]).to(torch.float32)).to(D.device)
    Dm = (D @ S).double()
    if c.filter_waffle:
        wm = S.T.double() @ waffle.double()  # waffle seen in master coordinates
        wm = wm / wm.norm()
        Dm = Dm - (Dm @ wm)[:, None] * wm[None, :]
    inv, sv, keep = _truncated_inverse(Dm, c.max_condition)
    M = (S.double() @ inv).to(torch.float32)
    # Best fit over the pupil: c* = (F^T W F)^-1 F^T W Phi. A tiny Tikhonov term keeps
    # actuators that barely touch the pupil from taking huge, cancelling values.
    F = dm.influence_matrix().double()
    W = pupil.reshape(-1, 1).to(F)
    H = F.T @ (F * W)
    H = H + 1e-6 * H.diagonal().mean() * torch.eye(H.shape[0], dtype=H.dtype, device=H.device)
    Hinv = torch.linalg.inv(H).to(torch.float32)
    return Calibration(D, M, Hinv, S, weak, waffle, sv.to(torch.float32), int(keep.sum()))


def _truncated_inverse(D: torch.Tensor, max_condition: float):
    """Pseudo-inverse of the float64 ``D`` keeping singular values >= sigma_max / max_condition;
    returns (inverse, singular values, kept mask)."""
    U, sv, Vh = torch.linalg.svd(D, full_matrices=False)
    keep = sv >= sv[0] / max_condition
    return (Vh[keep].T / sv[keep]) @ U[:, keep].T, sv, keep


# The plain pseudo-inverse's cut: 1e6 keeps every mode a float32 D resolves above its rounding
# (~1e-7 sigma_max) and drops only a numerical null space, as numpy's and torch's pinv do.
PLAIN_MAX_CONDITION = 1e6


def plain_command_matrix(interaction_matrix: torch.Tensor) -> torch.Tensor:
    """M = D+ [n_act, n_slopes] (nm per arcsec, float32): the plain pseudo-inverse of
    ``interaction_matrix`` [n_slopes, n_act] (arcsec per nm), with no slaving, no waffle
    filter and no conditioning cut beyond :data:`PLAIN_MAX_CONDITION`. The same bits as
    :func:`calibrate`'s command matrix for ``dm.weak_actuators = "none"``,
    ``calibration.filter_waffle = False`` and ``calibration.max_condition = 1e6``."""
    with single_threaded():
        inv, _, _ = _truncated_inverse(interaction_matrix.double(), PLAIN_MAX_CONDITION)
        return inv.to(torch.float32)


def best_fit_command(calib: Calibration, dm: DeformableMirror, pupil: torch.Tensor,
                     opd_nm: torch.Tensor) -> torch.Tensor:
    """[B, n, n] OPD -> [B, n_act] least-squares DM fit over the pupil (F+ Phi), nm."""
    return matmul_right(dm.project(opd_nm * pupil), calib.fit_normal_inverse.T)
