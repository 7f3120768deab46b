"""Parquet page checksums: how the LeRobot files are written and checked when read.

Parquet stores an optional CRC-32 of every page (data and dictionary pages) in its
header; pyarrow writes it with ``write_page_checksum=True`` and checks it with
``page_checksum_verification=True`` (neither is on by default). Without them a flipped
bit inside a page is read as other numbers, with no error (snappy catches some of
them, not all). Files without checksums (written by lerobot itself) still read: their
pages have nothing to check.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["PARQUET_WRITE_OPTIONS", "verify_parquet"]

#: Keyword arguments of every parquet write of the LeRobot export (``pq.ParquetWriter``,
#: ``pq.write_table``): lerobot's own compression plus a CRC-32 in every page header
#: (each file's writer chooses its dictionaries).
PARQUET_WRITE_OPTIONS = {"compression": "snappy", "write_page_checksum": True}


def verify_parquet(path: str | os.PathLike) -> None:
    """Read every page of the parquet file at ``path``, one row group at a time,
    checking each page's CRC where it has one.

    Raises ``OSError`` or ``pyarrow.ArrowException`` (a failed CRC, a truncated file,
    a page that does not decompress); the caller names the dataset.
    """
    import pyarrow.parquet as pq

    f = pq.ParquetFile(Path(path), page_checksum_verification=True)
    for g in range(f.num_row_groups):
        f.read_row_group(g)
