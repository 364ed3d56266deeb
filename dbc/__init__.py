"""The CAN contract shared by ECU and plant: the DBC, its codec, end-to-end
protection, receive checks, the bus layer and the constants both ends enforce."""

from pathlib import Path

DBC_PATH = Path(__file__).with_name("hil_nmpc.dbc")
