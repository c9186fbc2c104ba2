"""Deformable mirror: Fried geometry, Gaussian influence functions, controlled actuators."""

from __future__ import annotations

import math

import torch

from aocompanion.sim.batching import matmul_left, matmul_right
from aocompanion.sim.config import SystemConfig


class DeformableMirror:
    """A continuous-facesheet DM whose actuators sit on the subaperture corners.

    Influence function of actuator k: exp(ln(coupling) · |r - r_k|² / pitch²), i.e. the
    value ``coupling`` at the neighbouring actuator; separable in x and y, so a surface is
    ``G @ C @ G.T`` with G [n_px, n_act_axis] and C the actuator grid — no per-actuator loop.
    Commands are in nm of optical path difference removed from the wavefront (the mirror's
    factor 2 on reflection is folded into this unit).

    Controlled actuators are the corners of valid subapertures (Fried geometry).
    """

    def __init__(self, cfg: SystemConfig, valid_subapertures: torch.Tensor,
                 device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        na = cfg.dm.n_actuators
        self.n_axis = na
        pitch = cfg.subaperture_m
        xa = (torch.arange(na, dtype=torch.float64) - (na - 1) / 2) * pitch
        xp = (torch.arange(cfg.n_pupil_px, dtype=torch.float64) + 0.5) * cfg.pixel_scale_m - cfg.telescope.diameter_m / 2
        G = torch.exp(math.log(cfg.dm.coupling) * ((xp[:, None] - xa[None, :]) / pitch) ** 2).to(torch.float32)
        # Influence far from an actuator falls into float32 denormals, which cost ~100 cycles
        # per product on x86 (the surface GEMM ran 15x slower); below 1e-30 of the actuator's
        # peak they change no surface value, so they are set to zero.
        self.G = torch.where(G < 1e-30, torch.zeros_like(G), G).to(self.device)  # [n_px, na]
        v = valid_subapertures.cpu()
        ctrl = torch.zeros(na, na, dtype=torch.bool)
        ctrl[:-1, :-1] |= v
        ctrl[1:, :-1] |= v
        ctrl[:-1, 1:] |= v
        ctrl[1:, 1:] |= v
        self.controlled = ctrl.to(self.device)  # [na(y), na(x)]
        self.index = ctrl.reshape(-1).nonzero().squeeze(-1).to(self.device)
        self.n_act = int(self.index.numel())
        self.positions_m = torch.stack(torch.meshgrid(xa, xa, indexing="ij"), -1).reshape(-1, 2)[
            self.index.cpu()].to(torch.float32)  # (y, x)

    def grid(self, command_nm: torch.Tensor) -> torch.Tensor:
        """[B, n_act] -> [B, na, na] actuator grid (zeros on uncontrolled actuators); an
        index copy, differentiable in the commands."""
        B = command_nm.shape[0]
        flat = command_nm.new_zeros(B, self.n_axis * self.n_axis).index_copy(1, self.index, command_nm)
        return flat.reshape(B, self.n_axis, self.n_axis)

    def surface_nm(self, command_nm: torch.Tensor) -> torch.Tensor:
        """[B, n_act] commands (nm) -> [B, n_px, n_px] OPD the mirror removes (nm)."""
        return matmul_right(matmul_left(self.G, self.grid(command_nm)), self.G.T)

    def project(self, field: torch.Tensor) -> torch.Tensor:
        """Adjoint of ``surface_nm``: [B, n_px, n_px] -> [B, n_act] (= F^T x)."""
        g = matmul_right(matmul_left(self.G.T, field), self.G)
        return g.reshape(g.shape[0], -1)[:, self.index]

    def influence_matrix(self) -> torch.Tensor:
        """F: [n_px*n_px, n_act] (pixels × actuators), nm of OPD per nm of command."""
        eye = torch.eye(self.n_act, device=self.device)
        return self.surface_nm(eye).reshape(self.n_act, -1).T
