"""Operator-assist CAN gateway for forestry hydraulic manipulators (LP-19 feller-buncher)."""

__version__ = "0.1.0"
