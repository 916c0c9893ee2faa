"""``skyleash-sitl chaos``: the seeded UDP chaos proxy of :mod:`sitl.chaos`."""

from sitl.chaos import add_parser

__all__ = ["add_parser"]
