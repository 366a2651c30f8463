"""Text files from users: UTF-8 (a byte order mark dropped), or an error that names the file and the first bad byte.

Spreadsheets save CSV with a BOM, or as UTF-16; both are met by the readers of input files and result CSVs.
"""
from __future__ import annotations

import codecs
from pathlib import Path

from cosim.errors import OptionError


def read_text(path: Path, what: str = "--input-file") -> str:
    """The text of the UTF-8 file `path`, a leading byte order mark dropped; an OptionError naming `what` and the
    file, and the byte offset (and line) of the first byte that is not UTF-8, or the reason it cannot be read."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise OptionError(f"{what} {str(path)!r}: {e.strerror or e}") from None
    skip = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    try:
        return data[skip:].decode("utf-8")
    except UnicodeDecodeError as e:
        offset = skip + e.start
        line = data[:offset].count(b"\n") + 1
        hint = " (it is UTF-16: save it as UTF-8 CSV)" if data[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE) \
            else " (save it as UTF-8 CSV)"
        raise OptionError(f"{what} {path.name}: not UTF-8 text: byte 0x{data[offset]:02x} at byte offset "
                          f"{offset} (line {line}){hint}") from None
