"""Tables of the transparency log (schema: migrations/versions/0003_transparency.py), declared as created.

`tlog_tiles` holds the C2SP hash tiles (a row per level and index; the database lets a tile only grow);
`tlog_checkpoints` every published checkpoint as served, cosignatures included (append-only).
"""

from __future__ import annotations

from sqlalchemy import BigInteger, Integer, LargeBinary, Text
from sqlmodel import Field, SQLModel


class TileRow(SQLModel, table=True):
    """Up to 256 concatenated SHA-256 hashes of tree level 8 * level, tile number idx."""

    __tablename__ = "tlog_tiles"

    level: int = Field(primary_key=True, sa_type=Integer, sa_column_kwargs={"autoincrement": False})
    idx: int = Field(primary_key=True, sa_type=BigInteger, sa_column_kwargs={"autoincrement": False})
    hashes: bytes = Field(sa_type=LargeBinary)


class CheckpointRow(SQLModel, table=True):
    """A signed checkpoint: tree size and root, the log's origin, the note with cosignatures, when made."""

    __tablename__ = "tlog_checkpoints"

    size: int = Field(primary_key=True, sa_type=BigInteger, sa_column_kwargs={"autoincrement": False})
    root_hash: bytes = Field(sa_type=LargeBinary)
    origin: str = Field(sa_type=Text)
    note: str = Field(sa_type=Text)
    created_at: str = Field(sa_type=Text)
    created_ms: int = Field(sa_type=BigInteger)


class CertificateEntriesRow(SQLModel, table=True):
    """A certificate's admission entry and the entry behind its current status (ledger seqs)."""

    __tablename__ = "tlog_certificate_entries"

    certificate_id: str = Field(primary_key=True, sa_type=Text)
    admission_seq: int | None = Field(default=None, sa_type=BigInteger)
    status_seq: int = Field(sa_type=BigInteger)
