"""Small Warp device functions shared by more than one op module (one floor below them, so that the
modules that re-export each other's ops need not import each other for them).
"""
from __future__ import annotations

from ._warp import wp


@wp.func
def signum(v: wp.Float):
    """sign(v) with sign(0) = 0, the subgradient torch uses for |v| (wp.sign(0) is 1)."""
    zero = type(v)(0.0)
    one = type(v)(1.0)
    return wp.where(v > zero, one, wp.where(v < zero, -one, zero))
