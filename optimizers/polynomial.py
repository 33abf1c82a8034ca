"""Exact polynomials for certificates: the one implementation lives in :mod:`doeflow.doe.polynomial`."""

from doeflow.doe.polynomial import Polynomial

__all__ = ["Polynomial"]
