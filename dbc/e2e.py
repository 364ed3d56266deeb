"""End-to-end protection of a frame: 4-bit alive counter + CRC-8 SAE J1850.

Profile (AUTOSAR E2E profile-1 style, layout fixed by the DBC): the CRC covers the
message's 16-bit data id (E2EDataID attribute, low byte first) followed by payload
bytes 0..6; the CRC sits in byte 7 and the alive counter in the upper nibble of
byte 6. crccheck (a cantools dependency) has this CRC but costs ~10-16 us a frame in
pure Python, on every one of the ~900 frames/s each end handles; the 256-entry table
below does it in ~1 us and is checked against crccheck in tests/dbc/test_codec.py.
"""

J1850_POLY = 0x1D


def _crc8_table(poly: int) -> tuple:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _crc8_table(J1850_POLY)

CRC_BYTE = 7          # crc8 signal: start bit 56, 8 bits
COUNTER_MODULO = 16   # alive_counter: start bit 52, 4 bits


def crc8(data_id: int, payload: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF) over data id and bytes 0..6."""
    table = _TABLE
    crc = table[0xFF ^ (data_id & 0xFF)]
    crc = table[crc ^ ((data_id >> 8) & 0xFF)]
    for i in range(CRC_BYTE):
        crc = table[crc ^ payload[i]]
    return crc ^ 0xFF


def protect(data_id: int, frame: bytearray) -> bytearray:
    """Write the CRC into byte 7 of an 8-byte frame whose counter is already packed."""
    frame[CRC_BYTE] = crc8(data_id, frame)
    return frame


def check(data_id: int, frame: bytes) -> bool:
    return len(frame) > CRC_BYTE and frame[CRC_BYTE] == crc8(data_id, frame)


def counter_delta(previous: int, current: int) -> int:
    """Forward distance from the previous to the current alive counter (0 = repeated)."""
    return (current - previous) % COUNTER_MODULO
