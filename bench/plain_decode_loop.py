"""The loop a user would write to decode a candump -L log with cantools (bench/replay_throughput.py).

One compiled regular expression per line for ``(ts) iface id#data``; cantools'
``db.decode_message(id, data)`` for the PI and PD sensor ids, the other lines skipped; the
number of frames decoded written to OUT.

    python bench/plain_decode_loop.py LOG OUT
"""

import re
import sys
from pathlib import Path

import cantools

DBC = Path(__file__).resolve().parent.parent / "dbc" / "rtrate.dbc"


def main(log: str, out: str) -> None:
    db = cantools.database.load_file(DBC)
    sensor_ids = {db.get_message_by_name(name).frame_id for name in ("PI_SENSOR", "PD_SENSOR")}
    line_re = re.compile(r"\((\d+\.\d+)\) (\S+) ([0-9A-Fa-f]+)#([0-9A-Fa-f]*)")
    decoded = 0
    with open(log, encoding="utf-8") as lines:
        for line in lines:
            match = line_re.match(line)
            if match is None:
                continue
            _ts, _iface, ident, data = match.groups()
            frame_id = int(ident, 16)
            if frame_id in sensor_ids:
                db.decode_message(frame_id, bytes.fromhex(data))
                decoded += 1
    Path(out).write_text(f"{decoded}\n", encoding="utf-8")


if __name__ == "__main__":
    main(*sys.argv[1:3])
