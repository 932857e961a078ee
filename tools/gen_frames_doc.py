"""Generate docs/frames.md from dbc/lp19_gateway.dbc, so the frame reference can never drift from the DBC.

Usage: ``python tools/gen_frames_doc.py`` rewrites docs/frames.md; ``--check`` exits 1 if it is out of date.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Signal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbc import DBC_PATH  # noqa: E402  (needs ROOT on sys.path when run as a script)

DOC_PATH: Path = ROOT / "docs" / "frames.md"
"""Where the generated page lives."""


def _num(value: float | int | None) -> str:
    if value is None:
        return ""
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def _cell(text: str | None) -> str:
    return (text or "").replace("|", "\\|").replace("\n", " ")


def _j1939(frame_id: int) -> tuple[int, int, int]:
    priority = (frame_id >> 26) & 0x7
    pgn = (frame_id >> 8) & 0x3FFFF
    if (pgn >> 8) & 0xFF < 240:
        pgn &= 0x3FF00
    return priority, pgn, frame_id & 0xFF


def _period(message: Message) -> str:
    return f"{message.cycle_time} ms" if message.cycle_time else "event"


def _signal_row(sig: Signal) -> str:
    kind = ("signed" if sig.is_signed else "unsigned") + (", big endian" if sig.byte_order == "big_endian" else "")
    cells = [
        f"`{sig.name}`", str(sig.start), str(sig.length), kind, f"{_num(sig.scale)} / {_num(sig.offset)}",
        _num(sig.minimum), _num(sig.maximum), _cell(sig.unit), _cell(sig.comment),
    ]
    return "| " + " | ".join(cells) + " |"


def _message_section(message: Message) -> list[str]:
    priority, pgn, sa = _j1939(message.frame_id)
    lines = [
        f"## {message.name} — 0x{message.frame_id:08X}",
        "",
        f"PGN 0x{pgn:04X} ({pgn}), priority {priority}, source address 0x{sa:02X} ({', '.join(message.senders)}), "
        f"period {_period(message)}, {message.length} bytes"
        + (f", send type {message.send_type}" if message.send_type else "") + ".",
        "",
    ]
    if message.comment:
        lines += [_cell(message.comment), ""]
    lines += [
        "| Signal | Start bit | Length | Type | Factor / offset | Min | Max | Unit | Comment |",
        "| --- | ---: | ---: | --- | --- | ---: | ---: | --- | --- |",
    ]
    lines += [_signal_row(sig) for sig in sorted(message.signals, key=lambda s: s.start)]
    lines.append("")
    for sig in sorted(message.signals, key=lambda s: s.start):
        if not sig.choices:
            continue
        lines += [f"Values of `{sig.name}`:", "", "| Raw | Meaning |", "| ---: | --- |"]
        lines += [f"| {raw} | {_cell(str(name))} |" for raw, name in sorted(sig.choices.items())]
        lines.append("")
    return lines


def render(db: Database, source_name: str = "dbc/lp19_gateway.dbc") -> str:
    """The Markdown page for ``db``: bus facts, an id summary, then per message its J1939 fields, signals, enums."""
    attrs = db.dbc.attributes if db.dbc else {}

    def attr(name: str) -> str:
        return str(attrs[name].value) if name in attrs else "?"

    lines = [
        "# LP-19 gateway CAN frames",
        "",
        f"Generated from `{source_name}` by `tools/gen_frames_doc.py`; do not edit by hand.",
        "",
        f"Bus {attr('BusType')}, {attr('Baudrate')} bit/s, protocol {attr('ProtocolType')}, 29-bit ids. "
        "Start bits and lengths are DBC (Intel, little endian) bit positions: bit b of byte n is 8·n + b.",
        "",
    ]
    for bus in db.buses:
        if bus.comment:
            lines += [_cell(bus.comment), ""]
    lines += ["| Node | Comment |", "| --- | --- |"]
    lines += [f"| {node.name} | {_cell(node.comment)} |" for node in db.nodes]
    lines += [
        "",
        "| Id | Message | PGN | Priority | SA | Sender | Period | Length |",
        "| --- | --- | --- | ---: | --- | --- | --- | ---: |",
    ]
    for message in db.messages:
        priority, pgn, sa = _j1939(message.frame_id)
        lines.append(
            f"| 0x{message.frame_id:08X} | {message.name} | 0x{pgn:04X} | {priority} | 0x{sa:02X} | "
            f"{', '.join(message.senders)} | {_period(message)} | {message.length} |"
        )
    lines.append("")
    for message in db.messages:
        lines += _message_section(message)
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write docs/frames.md, or with --check report whether it matches the DBC (exit 1 if not)."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="only compare, exit 1 if docs/frames.md is stale")
    args = parser.parse_args(argv)
    text = render(cantools.database.load_file(str(DBC_PATH), strict=True))
    if args.check:
        current = DOC_PATH.read_text(encoding="utf-8") if DOC_PATH.exists() else ""
        if current != text:
            print(f"{DOC_PATH} is out of date: run python tools/gen_frames_doc.py", file=sys.stderr)
            return 1
        return 0
    DOC_PATH.parent.mkdir(parents=True, exist_ok=True)
    DOC_PATH.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
