"""Fused kernels of the loop's hot path, compiled by ``torch.compile``.

Why compiled: each stage of a frame is a chain of elementwise operations over arrays of a
few MB (the spots' fields, |E|² and binning, the hash, the Poisson search, centroiding,
Catmull–Rom interpolation, piston removal). Run op by op, every link of the chain streams
the whole array through memory and pays the dispatcher; inductor's C++/OpenMP backend (gcc
is on every machine of this project) turns each chain into one vectorised loop. The matrix
products stay outside (``torch.bmm`` per simulation, see ``aocompanion.sim.batching``).

Batch invariance: every kernel is a map over simulations (and subapertures or pixels); its
reductions run over axes inside one simulation, whose length does not depend on the batch,
so a simulation's result does not depend on which others share the call (tested at B = 1,
8 and 13 on two threads). Shapes are compiled dynamic, so one compilation serves every
batch size; scalars are passed as 0-d tensors so that a new configuration does not
recompile.

``AOC_COMPILE=0`` in the environment runs the same functions eagerly (debugging, or a
machine without a C++ compiler); the two modes agree to float32 rounding, not bit for bit.
A compilation failure is logged once and the process continues eagerly.
"""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Callable

import torch
import torch.fx.experimental._config

from aocompanion.sim import rng

log = logging.getLogger(__name__)


def compile_enabled() -> bool:
    """Whether the hot-path kernels are compiled (``AOC_COMPILE``, default on)."""
    return os.environ.get("AOC_COMPILE", "1").strip().lower() not in ("0", "false", "no", "off")


_settings_depth = 0


@contextlib.contextmanager
def compile_settings():
    """The compiler settings the kernels need (see :class:`_Fused`), for a block of kernel
    calls: the loop enters it once per run instead of once per call (~20 us each). Scoped,
    so that other users of ``torch.compile`` in the same process keep their defaults."""
    global _settings_depth
    with torch._dynamo.config.patch(automatic_dynamic_shapes=False, automatic_dynamic_local_pgo=False,
                                    recompile_limit=64, accumulated_recompile_limit=1024), \
            torch.fx.experimental._config.patch(backed_size_oblivious=True):
        _settings_depth += 1
        try:
            yield
        finally:
            _settings_depth -= 1


class _Fused:
    """A function compiled on its first call, eager when disabled or when compilation fails
    on this machine.

    Only the leading (batch) dimension of the arguments at positions ``batched`` is compiled
    dynamic, and size-obliviously, so that B = 1 runs the same kernel as any other B (a
    kernel specialised to B = 1 has another loop structure and gave other last bits). Every
    other size is a compile-time constant: with them symbolic, the index arithmetic becomes
    runtime divisions and strided gathers that defeat vectorisation (measured 3-50x
    slower). A new configuration (other sizes) or thread count compiles once more.
    """

    # Compilations retried after a failure before the eager fallback. Why: a trace can fail
    # for a reason outside it and then succeed; the eager fallback would give other last bits
    # than the compiled kernel for the rest of the process. The case seen: dynamo's "Global
    # grad_mode state changed while dynamo tracing" in a Dask worker whose sampling profiler
    # held a torch frame (the clusters this package starts run without it:
    # aocompanion.data.generate.local_cluster).
    RETRIES = 1

    def __init__(self, fn: Callable, batched: tuple[int, ...]) -> None:
        self.fn = fn
        self.batched = batched
        self.__doc__ = fn.__doc__
        self.__name__ = fn.__name__
        self._compiled: Callable | None = None
        self._failed = False
        self._checked: set = set()

    def __call__(self, *args):
        if self._failed or not compile_enabled() or torch.is_grad_enabled():
            # autograd through the loop (closed-loop training) takes the eager path
            return self.fn(*args)
        if self._compiled is None:
            self._compiled = torch.compile(self.fn, fullgraph=True)
        for i in self.batched:
            torch._dynamo.maybe_mark_dynamic(args[i], 0)
        for attempt in range(1 + self.RETRIES):
            try:
                with contextlib.nullcontext() if _settings_depth else compile_settings():
                    out = self._compiled(*args)
                break
            except Exception as err:  # noqa: BLE001 - any backend failure: retried, then eager
                # The call came in under no_grad (checked above); a failed trace may leave the
                # thread's grad mode changed, and every later kernel would then run eagerly.
                torch.set_grad_enabled(False)
                if attempt < self.RETRIES:
                    log.warning("torch.compile of %s failed (%s: %s); compiling it again",
                                self.__name__, type(err).__name__, err)
                    continue
                log.warning("torch.compile of %s failed again (%s: %s); running it eagerly",
                            self.__name__, type(err).__name__, err)
                self._failed = True
                return self.fn(*args)
        return self._checked_output(args, out)

    def _checked_output(self, args, out: torch.Tensor) -> torch.Tensor:
        """The first call with each set of static shapes is checked against the eager
        function; a kernel that disagrees is miscompiled and runs eagerly from then on.

        Why: inductor has generated wrong vectorised tails for some sizes — the hash of
        :func:`uniform_f64` returned garbage for rows of 24 or 40 values (screens of 40 px, a
        2 m telescope) while 136 (the Gemini preset) was right, and NaN screens followed.
        The check costs one eager evaluation per new shape. Agreement: integers exactly;
        floats to within float32 rounding on all but 1 % of the elements (compiled and eager
        arithmetic differ in their last bits, and a Poisson count can flip by one)."""
        key = tuple((tuple(a.shape[1:]) if i in self.batched else tuple(a.shape), a.dtype)
                    if isinstance(a, torch.Tensor) else None for i, a in enumerate(args))
        if key in self._checked:
            return out
        ref = self.fn(*args)
        outs, refs = (out, ref) if isinstance(out, (tuple, list)) else ((out,), (ref,))
        ok = all(_agree(o, r) for o, r in zip(outs, refs))
        if not ok:
            log.warning("compiled %s disagrees with its eager version for shapes %s (inductor miscompile); "
                        "running it eagerly", self.__name__, key)
            self._failed = True
            return ref
        self._checked.add(key)
        return out


def _agree(out: torch.Tensor, ref: torch.Tensor) -> bool:
    """Compiled ``out`` against eager ``ref`` (:meth:`_Fused._checked_output`)."""
    if out.shape != ref.shape or out.dtype != ref.dtype:
        return False
    if not out.dtype.is_floating_point:
        return torch.equal(out, ref)
    if not out.numel():
        return True
    bad = ~torch.isclose(out, ref, rtol=1e-4, atol=1e-6 * float(ref.abs().max()), equal_nan=True)
    return float(bad.float().mean()) <= 0.01


def fused(*batched: int) -> Callable[[Callable], _Fused]:
    """Decorator: compile ``fn`` with the leading dimension of the arguments at positions
    ``batched`` dynamic (see :class:`_Fused`)."""
    return lambda fn: _Fused(fn, batched)


# ---------------------------------------------------------------------------- atmosphere
@fused(0, 1, 2, 3, 4)
def stream_key4(seed: torch.Tensor, w1: torch.Tensor, w2: torch.Tensor, w3: torch.Tensor,
                w4: torch.Tensor) -> torch.Tensor:
    """``rng.stream_key(seed, w1, w2, w3, w4)`` for int64 tensors [K], bit for bit, in one
    kernel (the screens' extrusion draws keys every frame: ~60 tiny operations eagerly)."""
    return rng.stream_key(seed, w1, w2, w3, w4)


@fused(0)
def uniform_f64(key: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """float64 uniforms shaped as ``like`` [K, n] (its values unused), element j of row k
    the uniform of (key[k], j): bit-identical to ``rng.uniform(key, n, torch.float64)``
    (integer hashing and an exact conversion), in one pass instead of a dozen over the
    initial screens' millions of draws."""
    return rng.uniform_from_bits(rng.hash_bits(key, like.shape[-1]), torch.float64)


@fused(0, 1, 2)
def layer_sum_piston_free(screens: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor,
                          weight: torch.Tensor, nm_per_rad: torch.Tensor) -> torch.Tensor:
    """Sum of the layers' Catmull–Rom-interpolated screens, piston removed.

    screens [B, L, N, N] (rad at the r0 wavelength, r0 = 1 m), wx / wy [B, L, 4] tap weights
    (the r0 scaling folded into wx) for pixels x-2 .. x+1, weight [n, n] pupil weights
    summing to 1 (the screen's margin is (N - n) / 2) -> OPD [B, n, n] in nm.
    """
    p = weight.shape[-1]
    m = (screens.shape[-1] - p) // 2
    s = screens[..., m - 2:m + p + 1, :]
    cols = s[..., m - 2:m - 2 + p] * wx[..., 0, None, None]
    for k in range(1, 4):
        cols = cols + s[..., m - 2 + k:m - 2 + k + p] * wx[..., k, None, None]
    ph = cols[..., 0:p, :] * wy[..., 0, None, None]
    for k in range(1, 4):
        ph = ph + cols[..., k:k + p, :] * wy[..., k, None, None]
    opd = ph.sum(dim=1) * nm_per_rad
    return opd - (opd * weight).sum((-2, -1), keepdim=True)


# ---------------------------------------------------------------------------- residual
@fused(0, 1)
def residual_metrics(phi: torch.Tensor, surface: torch.Tensor, weight: torch.Tensor,
                     amplitude: torch.Tensor, rad_per_nm: torch.Tensor):
    """Residual OPD and its per-frame metrics in one pass.

    phi, surface [B, n, n] nm (phi piston-free); weight [n, n] pupil weights summing to 1;
    amplitude [n, n] science pupil amplitude; rad_per_nm at the science wavelength.
    Returns resid [B, n, n] (piston removed), rms_nm [B], open-loop rms_nm [B], phase
    variance [B] (rad², for Maréchal) and the unnormalised on-axis PSF value [B]
    |sum A exp(i phi)|², the centre of the science PSF without its Fourier transform.
    """
    r = phi - surface
    r = r - (r * weight).sum((-2, -1), keepdim=True)
    var_nm2 = (r * r * weight).sum((-2, -1))
    ol = (phi * phi * weight).sum((-2, -1)).sqrt()
    ph = r * rad_per_nm
    re = (amplitude * torch.cos(ph)).sum((-2, -1))
    im = (amplitude * torch.sin(ph)).sum((-2, -1))
    return r, var_nm2.sqrt(), ol, var_nm2 * rad_per_nm * rad_per_nm, re * re + im * im


# ---------------------------------------------------------------------------- DFT products
@fused(0)
def dft_transpose(g: torch.Tensor) -> torch.Tensor:
    """[B, ..., ny, (Re | Im) m] -> [B, ..., m, (Re | Im) ny]: the transposition between the
    two products of ``batching.separable_dft``. Compiled because the eager permute-copy of
    the small per-subaperture blocks (8 x 2 x 16 floats) runs element by element and cost
    more than the two matrix products around it (0.95 ms against 0.28 ms compiled per block
    of 8 simulations, AMX machine); a copy, so the same values either way."""
    *lead, ny, two_m = g.shape
    m, nl = two_m // 2, len(lead)
    return g.reshape(*lead, ny, 2, m).permute(*range(nl), nl + 2, nl + 1, nl).reshape(*lead, m, 2 * ny)


# ---------------------------------------------------------------------------- WFS
def subapertures(field: torch.Tensor, p: int, valid_index: torch.Tensor) -> torch.Tensor:
    """[B, n, n] -> [B, n_valid, p, p]: the p×p blocks of the valid subapertures (row-major
    indices ``valid_index``), y then x inside each."""
    B, n, _ = field.shape
    ns = n // p
    s = field.reshape(B, ns, p, ns, p).permute(0, 1, 3, 2, 4).reshape(B, ns * ns, p, p)
    return s.index_select(1, valid_index)


@fused(0)
def subaperture_field(opd_nm: torch.Tensor, valid_index: torch.Tensor, amplitude: torch.Tensor,
                      rad_per_nm: torch.Tensor) -> torch.Tensor:
    """OPD [B, n, n] nm -> the subapertures' fields [B, n_valid, p, 2p] as [Re | Im] along
    the last axis (y, x inside a subaperture), ready for the real DFT product.
    amplitude [n_valid, p, p]."""
    ph = subapertures(opd_nm, amplitude.shape[-1], valid_index) * rad_per_nm
    return torch.cat([amplitude * torch.cos(ph), amplitude * torch.sin(ph)], dim=-1)


def _binned_intensity(f: torch.Tensor, sub: int, norm: torch.Tensor) -> torch.Tensor:
    """[B, nv, kx, (Re ky | Im ky)] fine-grid field -> [B, nv, det(x), det(y)] intensity."""
    m = f.shape[-1] // 2
    fr, fi = f[..., :m], f[..., m:]
    power = fr * fr + fi * fi
    d = m // sub
    if sub > 1:
        power = power.reshape(*power.shape[:-2], d, sub, d, sub).sum((-3, -1))
    return power / norm


def _centroid(img: torch.Tensor, pixel_x: torch.Tensor, threshold: torch.Tensor,
              scale: torch.Tensor) -> torch.Tensor:
    """Thresholded CoG of [B, nv, u, v] images -> [B, 2 nv] slopes (``scale`` per pixel);
    a subaperture with nothing above threshold reads 0."""
    peak = img.amax(dim=(-2, -1), keepdim=True)
    im = (img - threshold * peak).clamp_min(0)
    tot = im.sum(dim=(-2, -1))
    cx = (im.sum(dim=-1) * pixel_x).sum(-1)
    cy = (im.sum(dim=-2) * pixel_x).sum(-1)
    ok = tot > 0
    safe = torch.where(ok, tot, torch.ones_like(tot))
    cx = torch.where(ok, cx / safe, torch.zeros_like(cx))
    cy = torch.where(ok, cy / safe, torch.zeros_like(cy))
    return torch.cat([cx, cy], dim=-1) * scale


@fused(0)
def spot_images(f: torch.Tensor, pixel_x: torch.Tensor, norm: torch.Tensor) -> torch.Tensor:
    """Noise-free detector images [B, nv, det, det] (photons per incident photon) from the
    fine-grid field product [B, nv, det*sub, 2*det*sub]; pixel_x [det] (its length sets
    the detector size, hence the sub-sampling)."""
    return _binned_intensity(f, f.shape[-1] // 2 // pixel_x.shape[0], norm)


@fused(0)
def centroid(img: torch.Tensor, pixel_x: torch.Tensor, threshold: torch.Tensor,
             scale: torch.Tensor) -> torch.Tensor:
    """Thresholded CoG slopes [B, 2 nv] of detector images [B, nv, u, v]."""
    return _centroid(img, pixel_x, threshold, scale)


@fused(0)
def pixel_uniforms(key: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """float32 uniforms in (0, 1) shaped as ``like`` [B, ...]: element j of simulation b is
    the uniform of (key[b], flat index j), bit-identical to ``rng.uniform(key, n)``.

    Its own kernel: fused with the Poisson search, the integer hash makes inductor give up
    vectorising the whole loop (measured 25x slower)."""
    return rng.uniform_from_bits(rng.hash_bits(key, like[0].numel())).reshape(like.shape)


@fused(0, 1, 2)
def photon_counts(img: torch.Tensor, photons: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Poisson photon counts [B, nv, det, det] of noise-free images ``img`` (photons per
    incident photon, from :func:`spot_images`) seen with ``photons`` [B] per full
    subaperture per frame, from the uniforms ``u`` (same shape as img).

    A pointwise kernel of its own: fused behind the binning's reduction or in front of the
    centroid's, inductor recomputes the whole Poisson search per reduced element.
    """
    return rng.poisson_from_uniform(img * photons[:, None, None, None], u)
