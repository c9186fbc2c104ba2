"""Linear minimum-mean-square-error (MMSE) predictor of the best-fit slopes, and its controller.

The data-driven linear predictor of the AO literature (empirical-orthogonal-function or
"modal optimal" prediction): a regularised least-squares map from the last ``history`` POL
slope frames s(t-H+1 … t) to the best-fit slopes s*(t+lead) (design §2–3: H = 20, lead = 2),
fitted on simulator records or on the networks' training campaign, and run in closed loop as
u(t) = M ŝ(t+2) with no extra gain.

Reduced basis (why not all 20 × n_slopes = 8160 inputs)
-------------------------------------------------------
The command only depends on ŝ through M ŝ, and M annihilates every slope direction outside
its row space (waffle, the badly seen modes cut by the condition limit, and the slope patterns
no mirror shape produces). So slopes are first projected on ``basis``: K orthonormal slope
vectors spanning the row space of M (K = rank M = 218 modes for the Gemini preset). Nothing the
controller can act on is lost, and a ŝ built in that basis gives exactly the same command as
one built in full slope space.

Within that space the basis is chosen *phase-orthogonal* when the DM's phase metric
Q = Fᵀ W F (piston removed, W the pupil weights; see ``phase_metric``) is given: the columns
b_k are orthonormal in slope space and the residual phases F M b_k they cause are mutually
orthogonal over the pupil, so the phase variance is the sum of per-mode error variances and
per-mode fits minimise it exactly. This matters: with the plain SVD basis of M (orthogonal
commands, not phases) the per-mode fits lowered the command-space error but the cross-mode
phase terms grew, and at mag 16 the closed loop lost to the gain-0.35 integrator on 8 seeds
(mean K Strehl 0.69–0.70 vs 0.69, one seed 0.53); with the phase-orthogonal basis and the same
kind of training data it reached 0.74 on every seed above the integrator.
Two structures of the map in modal coordinates a = Bᵀ s:

- ``"modal"`` (default): each mode is predicted from its own H-frame history,
  â_k(t+2) = Σ_j w_kj a_k(t-j) — K independent H-tap Wiener filters, i.e. the per-mode optimal
  trade between temporal noise averaging and lag compensation (the generalisation of modal gain
  optimisation). K·H = 4 360 weights, well determined by a few thousand samples. Cross-mode
  terms (frozen flow moving energy between modes) are left out on purpose: on 8 simulations
  × 300 frames a full map (4 360 inputs per output) over-fits so badly that its validation error
  is ten times the persistence predictor's even at the best ridge parameter, and adding the ±1
  neighbouring modes of the SVD ordering already raises the validation error.
- ``"full"``: every mode from the history of all modes, H·K inputs per output (H·K² ≈ 950 000
  weights). Only for campaigns with many more samples than H·K = 4 360; kept for
  large-campaign studies.

The ridge parameter is relative: the penalty added to each group's Gram matrix is
``lambda × mean(diag(Gram))``, so one grid of dimensionless lambdas serves all modes and
magnitudes; it is chosen on the validation split by the mean squared error in slope space
(the MMSE criterion), and L1 and L2 errors per lambda are kept in ``predictor.fit_report``.

Units: slopes in arcsec, commands in nm. Statistics are accumulated in float64 (the Gram
matrices of 10⁵ samples lose digits in float32); prediction runs in float32.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Sequence

import numpy as np
import torch

from aocompanion.artefacts.checksum import load_checked, save_checked
from aocompanion.models.history import push_history
from aocompanion.sim.batching import matmul_right
from aocompanion.sim.protocol import ControlContext, Observation, slopes_to_maps

log = logging.getLogger(__name__)

STRUCTURES = ("modal", "full")
DEFAULT_LAMBDAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)


def phase_metric(influence: torch.Tensor, pupil: torch.Tensor) -> torch.Tensor:
    """Q [n_act, n_act] = Fcᵀ W Fc: the pupil-averaged, piston-removed phase overlap of the DM
    influence functions (nm² of phase variance per nm² of command).

    influence : [n_pix, n_act] (``AOSystem.dm.influence_matrix()``); pupil : [n, n] or
    [n_pix] transmission (``AOSystem.pupil``), normalised here to unit sum.
    """
    F = influence.detach().double().cpu()
    w = pupil.detach().double().cpu().reshape(-1)
    if F.ndim != 2 or F.shape[0] != w.numel():
        raise ValueError(f"influence must be [n_pix, n_act] with n_pix = pupil.numel() = {w.numel()}, "
                         f"got shape {tuple(F.shape)}")
    if not float(w.sum()) > 0:
        raise ValueError("pupil must have a positive total transmission")
    w = w / w.sum()
    Fc = F - (w @ F)[None]
    return Fc.T @ (Fc * w[:, None])


def system_phase_metric(system) -> torch.Tensor:
    """``phase_metric`` of an ``aocompanion.sim.loop.AOSystem`` (duck-typed: ``system.dm`` and
    ``system.pupil``), so that this module needs nothing from the simulator package."""
    return phase_metric(system.dm.influence_matrix(), system.pupil)


def modal_basis(command_matrix: torch.Tensor, phase: torch.Tensor | None = None, rtol: float = 1e-6) -> torch.Tensor:
    """Orthonormal basis [n_slopes, K] (float64) of the row space of M [n_act, n_slopes].

    K counts singular values of M above ``rtol × sigma_max``; M s = M B Bᵀ s for every s.
    With ``phase`` (Q [n_act, n_act] from ``phase_metric``) the columns are rotated so that the
    phases F M b_k are orthogonal over the pupil, ordered by decreasing phase per unit slope
    (module docstring); without it they are M's right singular vectors.
    """
    if command_matrix.ndim != 2:
        raise ValueError(f"command_matrix must be 2-D [n_act, n_slopes], got shape {tuple(command_matrix.shape)}")
    if not 0 < rtol < 1:
        raise ValueError(f"rtol = {rtol!r} is outside the accepted range (0, 1)")
    M = command_matrix.detach().double().cpu()
    _, sv, vh = torch.linalg.svd(M, full_matrices=False)
    k = int((sv > rtol * sv[0]).sum())
    basis = vh[:k].T.contiguous()
    if phase is None:
        return basis
    Q = phase.detach().double().cpu()
    if tuple(Q.shape) != (M.shape[0], M.shape[0]):
        raise ValueError(f"phase metric must be [{M.shape[0]}, {M.shape[0]}] (n_act²), got {tuple(Q.shape)}")
    # Q is positive semi-definite (piston is in its null space): a tiny ridge for Cholesky.
    L = torch.linalg.cholesky(Q + 1e-9 * Q.diagonal().mean() * torch.eye(Q.shape[0], dtype=Q.dtype))
    _, _, rot = torch.linalg.svd(L.T @ M @ basis, full_matrices=False)
    return (basis @ rot.T).contiguous()


def modal_prediction(p, history: torch.Tensor) -> torch.Tensor:
    """The predicted modal coefficients [B, K] of ``p`` (anything with ``basis``, ``weights``,
    ``history``, ``n_slopes`` and ``structure``: a ``LinearPredictor`` or its trainable twin)
    from a [B, H, n_slopes] POL history; differentiable in ``p.weights``."""
    if history.ndim != 3 or tuple(history.shape[1:]) != (p.history, p.n_slopes):
        raise ValueError(f"history must be [B, {p.history}, {p.n_slopes}], got {tuple(history.shape)}")
    a = matmul_right(history.to(p.basis.dtype), p.basis)  # [B, H, K]
    if p.structure == "modal":
        # elementwise product and a reduction over the lag axis: no cross-simulation GEMM
        return (a * p.weights.T.unsqueeze(0)).sum(1)
    return matmul_right(a.reshape(a.shape[0], 1, -1), p.weights).squeeze(1)


# the command matrix a predictor file fitted for the loop's own M records (the default of every
# file and manifest entry fitted before the matrix was recorded)
REGULARISED = "regularised"


class PredictorFile:
    """What the fitted linear predictors share: a file of tensors and plain values with a
    format name and a content checksum, written atomically and checked on load.

    A subclass sets ``FORMAT`` (the file's format name), ``WHAT`` (its name in messages),
    ``KIND`` (its name in the shipped set and the figures' registry) and ``FILE`` (the file name
    the pipeline gives it under a preset's ``linear/`` model directory), and implements
    :meth:`state` and :meth:`from_state`. Every subclass is listed in :attr:`formats`, which the
    shipped-weights registry reads.
    """

    FORMAT: str
    WHAT: str
    KIND: str
    FILE: str
    #: the file name of a fit for the plain pseudo-inverse of D (:meth:`fitted_for` 'plain'),
    #: beside ``FILE``; None for a predictor of slopes, which serves either command matrix
    PLAIN_FILE: str | None = None
    #: format name -> class, filled as the subclasses are defined
    formats: dict[str, type["PredictorFile"]] = {}

    def fitted_for(self) -> str:
        """The command matrix whose modes the predictor predicts: :data:`REGULARISED` (the loop's
        M) or ``"plain"`` (D+, ``aoc fit-linear --reconstructor plain``)."""
        return REGULARISED

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        if "FORMAT" in cls.__dict__:
            PredictorFile.formats[cls.FORMAT] = cls

    def state(self) -> dict:  # pragma: no cover - abstract
        """The file's content without its format name."""
        raise NotImplementedError

    @classmethod
    def from_state(cls, d: dict):  # pragma: no cover - abstract
        """The predictor a file's content describes."""
        raise NotImplementedError

    def state_dict(self) -> dict:
        return {"format": self.FORMAT, **self.state()}

    def save(self, path: str | os.PathLike) -> None:
        """Write the predictor to a ``.pt`` file (tensors and plain Python values only, with a
        content checksum), atomically: a kill during the write leaves any previous file."""
        save_checked(path, self.state_dict())

    @classmethod
    def _check_loaded(cls, d: dict, path) -> None:
        """More checks of a loaded file's content (ValueError naming ``path``)."""

    @classmethod
    def load(cls, path: str | os.PathLike):
        """Read a file written by :meth:`save`; FileNotFoundError or ValueError naming the file
        when it is missing, unreadable, not this kind of predictor, or fails its checksum."""
        d = load_checked(path, cls.FORMAT, cls.WHAT)
        cls._check_loaded(d, path)
        return cls.from_state(d)


class LinearPredictor(PredictorFile):
    """ŝ(t+lead) = B · W(Bᵀ s(t-H+1 … t)) — see the module docstring.

    Attributes
    ----------
    basis : [n_slopes, K] float32, orthonormal columns.
    weights : ``"modal"``: [K, H] (weight of lag-ordered frame j for mode k, oldest frame
        first); ``"full"``: [H·K, K] acting on the flattened [H, K] modal history.
    history, lead : frames of input and frames ahead of the last input.
    ridge : the chosen relative ridge parameter.
    fit_report : per-lambda validation errors and the persistence baseline (see
        ``fit_linear_predictor``).
    """

    def __init__(self, basis: torch.Tensor, weights: torch.Tensor, history: int = 20, lead: int = 2,
                 structure: str = "modal", ridge: float = float("nan"), fit_report: dict | None = None) -> None:
        if structure not in STRUCTURES:
            raise ValueError(f"structure = {structure!r} is not one of {', '.join(STRUCTURES)}")
        if not (isinstance(history, int) and history >= 1):
            raise ValueError(f"history = {history!r} must be an integer >= 1")
        if not (isinstance(lead, int) and lead >= 0):
            raise ValueError(f"lead = {lead!r} must be an integer >= 0")
        if basis.ndim != 2:
            raise ValueError(f"basis must be [n_slopes, K], got shape {tuple(basis.shape)}")
        K = basis.shape[1]
        expected = (K, history) if structure == "modal" else (history * K, K)
        if tuple(weights.shape) != expected:
            raise ValueError(f"weights have shape {tuple(weights.shape)}, expected {expected} for "
                             f"structure {structure!r}, K = {K}, history = {history}")
        self.basis = basis.detach().to(torch.float32).cpu().contiguous()
        self.weights = weights.detach().to(torch.float32).cpu().contiguous()
        self.history, self.lead, self.structure = history, lead, structure
        self.ridge = float(ridge)
        self.fit_report = dict(fit_report or {})

    @property
    def n_slopes(self) -> int:
        return int(self.basis.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.basis.shape[1])

    def to(self, device: torch.device | str) -> "LinearPredictor":
        self.basis = self.basis.to(device)
        self.weights = self.weights.to(device)
        return self

    def predict_modes(self, history: torch.Tensor) -> torch.Tensor:
        """[B, H, n_slopes] POL history (arcsec, oldest first) -> [B, K] predicted modal
        coefficients of s*(t+lead). Computed per simulation (batch-independent)."""
        return modal_prediction(self, history)

    def predict(self, history: torch.Tensor) -> torch.Tensor:
        """[B, H, n_slopes] POL history (arcsec) -> [B, n_slopes] ŝ(t+lead) in arcsec."""
        return matmul_right(self.predict_modes(history), self.basis.T)

    def map_filter(self, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The predictor as a network skip (``aocompanion.models.modal_filter.ModalFilter``):
        (modes [K, 2, n, n] — the basis columns as slope maps on ``mask`` [n, n], orthonormal —,
        taps [K, H]). Only the ``"modal"`` structure is a per-mode filter. Scale-free: the
        filter is linear, so it predicts normalised maps as it predicts arcsec."""
        if self.structure != "modal":
            raise ValueError(f"only a 'modal' linear predictor is a per-mode filter, this one is {self.structure!r}")
        modes = slopes_to_maps(self.basis.T.cpu(), torch.as_tensor(mask, dtype=torch.bool).cpu())
        return modes.contiguous(), self.weights.cpu().clone()

    # ------------------------------------------------------------------ persistence
    FORMAT, WHAT, KIND, FILE = "aocompanion.linear_predictor/1", "linear predictor", "linear", "linear.pt"
    PLAIN_FILE = "linear_plain.pt"

    def fitted_for(self) -> str:
        # recorded by aoc fit-linear; files fitted before it was are the loop's
        return str(self.fit_report.get("command_matrix", REGULARISED))

    def state(self) -> dict:
        return {"basis": self.basis.cpu(), "weights": self.weights.cpu(), "history": self.history, "lead": self.lead,
                "structure": self.structure, "ridge": self.ridge, "fit_report": self.fit_report}

    @classmethod
    def from_state(cls, d: dict) -> "LinearPredictor":
        """The predictor a :meth:`state_dict` describes."""
        return cls(d["basis"], d["weights"], history=int(d["history"]), lead=int(d["lead"]),
                   structure=d["structure"], ridge=float(d["ridge"]), fit_report=d["fit_report"])

    @classmethod
    def _check_loaded(cls, d: dict, path) -> None:
        if not (torch.isfinite(d["weights"]).all() and torch.isfinite(d["basis"]).all()):
            raise ValueError(f"linear predictor {path} holds non-finite filter taps or modes")


class LinearFitter:
    """Accumulates the least-squares statistics of (history, target) batches in float64, then
    solves the ridge problem for a grid of lambdas (batched Cholesky over the modes).

    inputs : [N, H, n_slopes] POL slopes (arcsec, oldest first); targets : [N, n_slopes] s*.
    """

    def __init__(self, basis: torch.Tensor, history: int = 20, lead: int = 2, structure: str = "modal") -> None:
        if structure not in STRUCTURES:
            raise ValueError(f"structure = {structure!r} is not one of {', '.join(STRUCTURES)}")
        self.basis = basis.detach().double().cpu()
        self.history, self.lead, self.structure = int(history), int(lead), structure
        K, H = self.basis.shape[1], self.history
        if structure == "modal":
            self.gram = torch.zeros(K, H, H, dtype=torch.float64)
            self.cross = torch.zeros(K, H, dtype=torch.float64)
        else:
            self.gram = torch.zeros(H * K, H * K, dtype=torch.float64)
            self.cross = torch.zeros(H * K, K, dtype=torch.float64)
        self.n = 0

    def _check(self, inputs: torch.Tensor, targets: torch.Tensor) -> None:
        n_s = self.basis.shape[0]
        if inputs.ndim != 3 or tuple(inputs.shape[1:]) != (self.history, n_s):
            raise ValueError(f"inputs must be [N, {self.history}, {n_s}], got {tuple(inputs.shape)}")
        if tuple(targets.shape) != (inputs.shape[0], n_s):
            raise ValueError(f"targets must be [{inputs.shape[0]}, {n_s}], got {tuple(targets.shape)}")
        if not (torch.isfinite(inputs).all() and torch.isfinite(targets).all()):
            raise ValueError("inputs and targets must be finite (a run that lost lock should be left out)")

    def add(self, inputs: torch.Tensor, targets: torch.Tensor) -> None:
        """Add a batch of samples to the statistics."""
        self._check(inputs, targets)
        a = inputs.double().cpu() @ self.basis  # [N, H, K]
        y = targets.double().cpu() @ self.basis  # [N, K]
        if self.structure == "modal":
            self.gram += torch.einsum("njk,nik->kji", a, a)
            self.cross += torch.einsum("njk,nk->kj", a, y)
        else:
            x = a.reshape(a.shape[0], -1)
            self.gram += x.T @ x
            self.cross += x.T @ y
        self.n += int(inputs.shape[0])

    def solve(self, ridge: float) -> torch.Tensor:
        """Weights for one relative ridge parameter (``lambda × mean diag`` added per group)."""
        if not (math.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge = {ridge!r} is outside the accepted range [0, inf)")
        if self.n == 0:
            raise RuntimeError("no samples were added before solve()")
        G = self.gram if self.structure == "modal" else self.gram.unsqueeze(0)
        b = self.cross.unsqueeze(-1) if self.structure == "modal" else self.cross.unsqueeze(0)
        scale = G.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-30)[:, None, None]
        eye = torch.eye(G.shape[-1], dtype=G.dtype)
        L, info = torch.linalg.cholesky_ex(G + (ridge * scale + 1e-12 * scale) * eye)
        if bool((info != 0).any()):
            raise RuntimeError(f"the regularised Gram matrix is not positive definite at ridge = {ridge:g}; "
                               f"use a larger ridge parameter")
        w = torch.cholesky_solve(b, L)
        return w.squeeze(-1) if self.structure == "modal" else w.squeeze(0)

    def predictor(self, weights: torch.Tensor, ridge: float, report: dict | None = None) -> LinearPredictor:
        return LinearPredictor(self.basis, weights, self.history, self.lead, self.structure, ridge, report)


def _chunks(x: torch.Tensor, y: torch.Tensor, size: int):
    for i in range(0, x.shape[0], size):
        yield x[i:i + size], y[i:i + size]


def evaluate_predictor(predictor, inputs: torch.Tensor, targets: torch.Tensor, chunk: int = 1024) -> dict:
    """Mean absolute (L1, arcsec) and mean squared (L2, arcsec²) error over all samples and
    slopes of ``predictor(inputs)`` against ``targets``; ``predictor`` is a LinearPredictor
    or a callable [N, H, n_slopes] -> [N, n_slopes]."""
    fn = predictor.predict if isinstance(predictor, LinearPredictor) else predictor
    l1 = l2 = 0.0
    count = 0
    for x, y in _chunks(inputs, targets, chunk):
        e = fn(x.to(torch.float32)).double() - y.double()
        l1 += float(e.abs().sum())
        l2 += float((e * e).sum())
        count += e.numel()
    if count == 0:
        raise ValueError("no samples to evaluate")
    return {"l1": l1 / count, "l2": l2 / count}


def persistence_error(inputs: torch.Tensor, targets: torch.Tensor) -> dict:
    """Errors of the 'persistence' predictor ŝ(t+lead) = s(t) (the last POL frame)."""
    return evaluate_predictor(lambda x: x[:, -1], inputs, targets)


def fit_linear_predictor(inputs: torch.Tensor, targets: torch.Tensor, lambdas: Sequence[float] = DEFAULT_LAMBDAS,
                         val_inputs: torch.Tensor | None = None, val_targets: torch.Tensor | None = None, *,
                         basis: torch.Tensor | None = None, command_matrix: torch.Tensor | None = None,
                         phase: torch.Tensor | None = None, structure: str = "modal", lead: int = 2,
                         chunk: int = 1024) -> LinearPredictor:
    """Fit the ridge predictor on (inputs [N, H, n_slopes], targets [N, n_slopes]) in arcsec and
    choose lambda by the validation mean squared error.

    The basis is ``basis`` if given, else ``modal_basis(command_matrix, phase)`` (recommended,
    with the phase metric: see the module docstring), else the identity (one H-tap filter per
    slope). Without a
    validation split the smallest lambda wins (logged as a warning). ``fit_report`` of the
    result holds ``lambdas``, ``val_l1`` and ``val_l2`` per lambda, ``persistence_val_l1/l2``,
    the sample counts and the chosen ``ridge``.
    """
    lambdas = [float(v) for v in lambdas]
    if not lambdas or any(not (math.isfinite(v) and v >= 0) for v in lambdas):
        raise ValueError(f"lambdas = {lambdas!r} must be a non-empty list of finite values in [0, inf)")
    if (val_inputs is None) != (val_targets is None):
        raise ValueError("give both val_inputs and val_targets, or neither")
    if inputs.ndim != 3:
        raise ValueError(f"inputs must be [N, history, n_slopes], got shape {tuple(inputs.shape)}")
    if basis is None:
        if command_matrix is not None:
            if phase is None:
                log.warning("no phase metric given: using M's SVD basis, which can lose to the integrator "
                            "at the faint end (see aocompanion.control.linear)")
            basis = modal_basis(command_matrix, phase)
        else:
            basis = torch.eye(inputs.shape[-1], dtype=torch.float64)
    fitter = LinearFitter(basis, history=int(inputs.shape[1]), lead=lead, structure=structure)
    for x, y in _chunks(inputs, targets, chunk):
        fitter.add(x, y)
    return _select(fitter, lambdas, val_inputs, val_targets, chunk)


def _select(fitter: LinearFitter, lambdas: list[float], val_inputs, val_targets, chunk: int) -> LinearPredictor:
    report = {"lambdas": lambdas, "val_l1": [], "val_l2": [], "n_train": fitter.n, "structure": fitter.structure,
              "n_modes": int(fitter.basis.shape[1])}
    if val_inputs is None:
        ridge = min(lambdas)
        log.warning("no validation split: using the smallest ridge parameter %g", ridge)
        report.update(ridge=ridge, n_val=0)
        return fitter.predictor(fitter.solve(ridge), ridge, report)
    best = None
    for lam in lambdas:
        p = fitter.predictor(fitter.solve(lam), lam)
        err = evaluate_predictor(p, val_inputs, val_targets, chunk)
        report["val_l1"].append(err["l1"])
        report["val_l2"].append(err["l2"])
        log.info("linear predictor (%s, K=%d): lambda %g: val L1 %.4g arcsec, L2 %.4g arcsec^2",
                 fitter.structure, fitter.basis.shape[1], lam, err["l1"], err["l2"])
        if best is None or err["l2"] < best[0]:
            best = (err["l2"], lam, p)
    pers = persistence_error(val_inputs, val_targets)
    report.update(ridge=best[1], n_val=int(val_inputs.shape[0]), persistence_val_l1=pers["l1"],
                  persistence_val_l2=pers["l2"])
    log.info("chose lambda %g (val L2 %.4g); persistence val L1 %.4g, L2 %.4g", best[1], best[0],
             pers["l1"], pers["l2"])
    p = best[2]
    p.fit_report = report
    return p


def pairs_from_runs(datasets: Iterable, history: int = 20, lead: int = 2, start_frame: int = 0,
                    stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """(inputs [N, H, n_slopes], targets [N, n_slopes]) from simulator records.

    Uses ``ds.pol_slopes`` over ``history`` consecutive recorded frames t-H+1 … t and
    ``ds.best_fit_slopes`` of frame t + lead; only windows whose frames are all recorded and
    consecutive, with t-H+1 >= ``start_frame`` (e.g. the burn-in), are kept, every ``stride``
    frames. Simulations with non-finite slopes are dropped (logged).
    """
    if history < 1 or lead < 0 or stride < 1:
        raise ValueError(f"history = {history} (>= 1), lead = {lead} (>= 0), stride = {stride} (>= 1) out of range")
    xs, ys = [], []
    for ds in datasets:
        frames = np.asarray(ds.record_frame.values, dtype=int)
        pos = {int(f): i for i, f in enumerate(frames)}
        ends = [t for t in frames
                if t - history + 1 >= start_frame and all((t - j) in pos for j in range(history)) and (t + lead) in pos]
        ends = ends[::stride]
        if not ends:
            continue
        pol = torch.from_numpy(np.asarray(ds.pol_slopes.values, dtype=np.float32))
        fit = torch.from_numpy(np.asarray(ds.best_fit_slopes.values, dtype=np.float32))
        ok = torch.isfinite(pol).all(-1).all(-1) & torch.isfinite(fit).all(-1).all(-1)
        if not bool(ok.all()):
            log.warning("dropping %d simulation(s) with non-finite slopes", int((~ok).sum()))
        pol, fit = pol[ok], fit[ok]
        idx = torch.tensor([[pos[t - history + 1 + j] for j in range(history)] for t in ends])  # [n, H]
        tgt = torch.tensor([pos[t + lead] for t in ends])
        xs.append(pol[:, idx].reshape(-1, history, pol.shape[-1]))
        ys.append(fit[:, tgt].reshape(-1, fit.shape[-1]))
    if not xs:
        raise ValueError(f"no complete (history = {history}, lead = {lead}) windows in the records")
    return torch.cat(xs), torch.cat(ys)


def fit_from_runs(datasets: Sequence, val_datasets: Sequence | None = None, *, command_matrix: torch.Tensor,
                  phase: torch.Tensor | None = None, lambdas: Sequence[float] = DEFAULT_LAMBDAS, history: int = 20, lead: int = 2,
                  start_frame: int = 0, structure: str = "modal", val_fraction: float = 0.25) -> LinearPredictor:
    """Fit on simulator records (xarray Datasets from ``AOSystem.run``, slopes recorded over
    consecutive frames). Without ``val_datasets`` a ``val_fraction`` of each dataset's
    simulations, evenly spaced along ``sim`` (so a dataset ordered by magnitude puts every
    magnitude in both splits), forms the validation split — by simulation, never by frame, so
    correlated frames of one atmosphere do not land on both sides."""
    train = list(datasets)
    if val_datasets is None:
        if not 0 < val_fraction < 1:
            raise ValueError(f"val_fraction = {val_fraction!r} is outside the accepted range (0, 1)")
        split, val_datasets = [], []
        for ds in train:
            n = ds.sizes["sim"]
            n_val = max(1, int(round(val_fraction * n))) if n > 1 else 0
            val_idx = np.unique(np.round(np.linspace(0, n - 1, n_val)).astype(int)) if n_val else np.array([], int)
            split.append(ds.isel(sim=np.setdiff1d(np.arange(n), val_idx)))
            if n_val:
                val_datasets.append(ds.isel(sim=val_idx))
        train = split
    x, y = pairs_from_runs(train, history, lead, start_frame)
    xv = yv = None
    if val_datasets:
        xv, yv = pairs_from_runs(val_datasets, history, lead, start_frame)
    return fit_linear_predictor(x, y, lambdas, xv, yv, command_matrix=command_matrix, phase=phase,
                                structure=structure, lead=lead)


def _sample_batches(samples, context: ControlContext, batch_size: int):
    """(inputs [n, H, n_slopes], targets [n, n_slopes]) in arcsec from a TrainingSamples-like
    dataset of normalised maps (inputs [2H, n, n], target [2, n, n], ``scale_arcsec``)."""
    loader = torch.utils.data.DataLoader(samples, batch_size=batch_size, shuffle=False)
    scale = float(samples.scale_arcsec)
    for x, y in loader:
        n, c = x.shape[:2]
        maps = x.reshape(n, c // 2, 2, *x.shape[-2:])
        yield context.maps_to_slopes(maps.float()) * scale, context.maps_to_slopes(y.float()) * scale


def fit_from_samples(train_samples, val_samples, context: ControlContext, *, phase: torch.Tensor | None = None,
                     lambdas: Sequence[float] = DEFAULT_LAMBDAS, structure: str = "modal",
                     batch_size: int = 512) -> LinearPredictor:
    """Fit on the networks' training campaign: ``aocompanion.data.samples.TrainingSamples``
    train and val splits (normalised maps, converted back to arcsec with ``scale_arcsec``);
    ``phase``: the phase metric (``system_phase_metric(system)``), strongly recommended.
    Statistics are streamed batch by batch; the validation split is held in memory."""
    fitter = None
    for x, y in _sample_batches(train_samples, context, batch_size):
        if fitter is None:
            fitter = LinearFitter(modal_basis(context.command_matrix, phase), history=int(x.shape[1]),
                                  lead=int(getattr(train_samples, "lead", 2)), structure=structure)
        fitter.add(x, y)
    if fitter is None:
        raise ValueError("the training split holds no samples")
    parts = list(_sample_batches(val_samples, context, batch_size))
    if not parts:
        raise ValueError("the validation split holds no samples")
    xv = torch.cat([p[0] for p in parts])
    yv = torch.cat([p[1] for p in parts])
    return _select(fitter, [float(v) for v in lambdas], xv, yv, 1024)


class LinearPredictiveController:
    """u(t) = M ŝ(t+2) with ŝ from a ``LinearPredictor`` over the last H POL frames; batched.

    Before H frames exist after ``reset``, the history is padded by repeating the oldest frame
    available (as the networks' controllers do): a frozen stretch of real data, not zeros.
    ``predicted_slopes`` [B, n_slopes] (arcsec) holds the last ŝ, for the watchdog.
    """

    latency: int | None = None

    def __init__(self, predictor: LinearPredictor, name: str | None = None) -> None:
        self.predictor = predictor
        self.name = name or f"linear MMSE ({predictor.structure}, K={predictor.n_modes}, H={predictor.history})"
        self.buffer: torch.Tensor | None = None
        self.predicted_slopes: torch.Tensor | None = None

    def reset(self, context: ControlContext, batch: int) -> None:
        p = self.predictor
        if context.n_slopes != p.n_slopes:
            raise ValueError(f"controller {self.name!r}: the predictor was fitted for {p.n_slopes} slopes, "
                             f"the system has {context.n_slopes}")
        self.M = context.command_matrix.to(torch.float32)
        # The predictor's basis must span M's row space, else part of the command is lost
        # (a predictor fitted on a differently calibrated system).
        B = p.basis.to(self.M.device)
        lost = (self.M - (self.M @ B) @ B.T).norm() / self.M.norm()
        if float(lost) > 1e-3:
            raise ValueError(f"controller {self.name!r}: the predictor's basis misses {float(lost):.2%} of the "
                             f"command matrix; it was fitted on a different calibration")
        p.to(context.device)
        self.batch = int(batch)
        self.buffer = None
        self.predicted_slopes = None

    def step(self, obs: Observation) -> torch.Tensor:
        s = obs.pol_slopes
        if s is None:
            raise ValueError(f"controller {self.name!r} needs POL slopes (latency must not be 0)")
        self.buffer = push_history(self.buffer, s, self.predictor.history)
        self.predicted_slopes = self.predict(self.buffer)
        return matmul_right(self.predicted_slopes, self.M.T)

    def predict(self, history: torch.Tensor) -> torch.Tensor:
        """[B, H, n_slopes] POL history -> [B, n_slopes] ŝ(t+lead), arcsec (the hook variants
        of this controller override)."""
        return self.predictor.predict(history)
