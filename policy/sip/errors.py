"""The one exception the SIP maths raises for bad input."""

from __future__ import annotations


class SIPError(ValueError):
    """An interpolant, target, diffusion, grid or sampler argument that cannot be used."""
