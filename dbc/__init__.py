"""The gateway's CAN database, shipped with the package so an installed gateway finds it."""

from pathlib import Path

DBC_PATH: Path = Path(__file__).with_name("lp19_gateway.dbc")
