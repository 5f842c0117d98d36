"""The staggered (MAC) grid shared by the flow solver, the transport solver and the sensors.

Cells: nx x ny on [x0, x1] x [y0, y1], spacings hx, hy (hx != hy allowed).
- cell-centred fields (concentration, pressure) have shape (ny, nx): c[j, i] at (xc[i], yc[j]);
- u (x-velocity) lives on vertical faces: shape (ny, nx + 1), u[j, i] at (x0 + i hx, yc[j]);
- v (y-velocity) lives on horizontal faces: shape (ny + 1, nx), v[j, i] at (xc[i], y0 + j hy).
Face velocities are what a finite-volume transport step needs, and their discrete divergence is what the
projection method drives to zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from schemas.scenario import Domain


@dataclass(frozen=True)
class Grid:
    x0: float
    x1: float
    y0: float
    y1: float
    nx: int
    ny: int

    @classmethod
    def from_domain(cls, d: Domain) -> Grid:
        return cls(d.x[0], d.x[1], d.y[0], d.y[1], d.nx, d.ny)

    @property
    def hx(self) -> float:
        return (self.x1 - self.x0) / self.nx

    @property
    def hy(self) -> float:
        return (self.y1 - self.y0) / self.ny

    @cached_property
    def xc(self) -> np.ndarray:
        return self.x0 + (np.arange(self.nx) + 0.5) * self.hx

    @cached_property
    def yc(self) -> np.ndarray:
        return self.y0 + (np.arange(self.ny) + 0.5) * self.hy

    @cached_property
    def xf(self) -> np.ndarray:
        """x of the vertical faces, (nx + 1,)."""
        return self.x0 + np.arange(self.nx + 1) * self.hx

    @cached_property
    def yf(self) -> np.ndarray:
        """y of the horizontal faces, (ny + 1,)."""
        return self.y0 + np.arange(self.ny + 1) * self.hy

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Meshgrid (X, Y) of cell centres, each (ny, nx)."""
        return np.meshgrid(self.xc, self.yc)


@dataclass(frozen=True)
class FaceVelocity:
    """A velocity field on the faces of `grid`: u (ny, nx + 1), v (ny + 1, nx)."""

    grid: Grid
    u: np.ndarray
    v: np.ndarray

    def __post_init__(self) -> None:
        g = self.grid
        if self.u.shape != (g.ny, g.nx + 1) or self.v.shape != (g.ny + 1, g.nx):
            raise ValueError(f"face velocity shapes {self.u.shape}, {self.v.shape} do not fit grid {g.ny}x{g.nx}")

    def at_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Velocity averaged to the cell centres, each (ny, nx)."""
        return 0.5 * (self.u[:, :-1] + self.u[:, 1:]), 0.5 * (self.v[:-1, :] + self.v[1:, :])

    def divergence(self) -> np.ndarray:
        """Discrete divergence per cell, (ny, nx)."""
        g = self.grid
        return np.diff(self.u, axis=1) / g.hx + np.diff(self.v, axis=0) / g.hy

    @classmethod
    def uniform(cls, grid: Grid, velocity: tuple[float, float]) -> FaceVelocity:
        return cls(grid, np.full((grid.ny, grid.nx + 1), float(velocity[0])),
                   np.full((grid.ny + 1, grid.nx), float(velocity[1])))

    @classmethod
    def zero(cls, grid: Grid) -> FaceVelocity:
        return cls.uniform(grid, (0.0, 0.0))
