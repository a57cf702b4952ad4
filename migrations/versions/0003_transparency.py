"""Transparency log (SPEC §13): Merkle tiles and the signed checkpoints.

* ``tlog_tiles``: C2SP tlog-tiles hash tiles (height 8), one row per (level, index); ``hashes`` is the
  concatenation of up to 256 SHA-256 hashes. The rightmost tile of each level grows as leaves arrive; the
  database refuses to delete a tile, to change a full one, or to change the hashes already in a partial one.
* ``tlog_certificate_entries``: per certificate, the seq of its admission entry and of the entry behind its
  current status (its latest status or revocation entry, else the admission), kept with the tree, so a status
  document can carry the inclusion proof of exactly that entry without searching the ledger.
* ``tlog_checkpoints``: every checkpoint the log published, as served: the signed note with the witness
  cosignatures obtained before it was stored; append-only, and its size never shrinks.

Plain types only (BLOB/BYTEA through SQLAlchemy's LargeBinary); the guard triggers have a SQLite and a
PostgreSQL spelling.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

FULL_TILE_BYTES = 256 * 32


def upgrade() -> None:
    op.create_table(
        "tlog_tiles",
        sa.Column("level", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("idx", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("hashes", sa.LargeBinary, nullable=False),
    )
    op.create_table(
        "tlog_certificate_entries",
        sa.Column("certificate_id", sa.Text, primary_key=True),
        sa.Column("admission_seq", sa.BigInteger),
        sa.Column("status_seq", sa.BigInteger, nullable=False),
    )
    op.create_table(
        "tlog_checkpoints",
        sa.Column("size", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("root_hash", sa.LargeBinary, nullable=False),
        sa.Column("origin", sa.Text, nullable=False),
        sa.Column("note", sa.Text, nullable=False),
        sa.Column("created_at", sa.Text, nullable=False),
        sa.Column("created_ms", sa.BigInteger, nullable=False),
    )
    if op.get_bind().dialect.name == "postgresql":
        _postgres_guards()
    else:
        _sqlite_guards()


def _sqlite_guards() -> None:
    op.execute("""
        CREATE TRIGGER tlog_tiles_no_delete BEFORE DELETE ON tlog_tiles
        BEGIN SELECT RAISE(ABORT, 'tlog_tiles is append-only: DELETE refused'); END""")
    op.execute(f"""
        CREATE TRIGGER tlog_tiles_extend_only BEFORE UPDATE ON tlog_tiles
        WHEN NEW.level IS NOT OLD.level OR NEW.idx IS NOT OLD.idx
          OR length(OLD.hashes) >= {FULL_TILE_BYTES}
          OR length(NEW.hashes) < length(OLD.hashes)
          OR substr(NEW.hashes, 1, length(OLD.hashes)) IS NOT OLD.hashes
        BEGIN SELECT RAISE(ABORT, 'tlog_tiles: a tile may only grow'); END""")
    for table in ("tlog_checkpoints",):
        op.execute(f"""
            CREATE TRIGGER {table}_no_update BEFORE UPDATE ON {table}
            BEGIN SELECT RAISE(ABORT, '{table} is append-only: UPDATE refused'); END""")
        op.execute(f"""
            CREATE TRIGGER {table}_no_delete BEFORE DELETE ON {table}
            BEGIN SELECT RAISE(ABORT, '{table} is append-only: DELETE refused'); END""")
    op.execute("""
        CREATE TRIGGER tlog_checkpoints_grow BEFORE INSERT ON tlog_checkpoints
        WHEN NEW.size < COALESCE((SELECT MAX(size) FROM tlog_checkpoints), 0)
        BEGIN SELECT RAISE(ABORT, 'tlog_checkpoints: a checkpoint never shrinks the tree'); END""")


def _postgres_guards() -> None:
    op.execute(f"""
        CREATE FUNCTION tlog_tiles_guard() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
          IF TG_OP = 'DELETE' THEN RAISE EXCEPTION 'tlog_tiles is append-only: DELETE refused'; END IF;
          IF NEW.level <> OLD.level OR NEW.idx <> OLD.idx OR length(OLD.hashes) >= {FULL_TILE_BYTES}
             OR length(NEW.hashes) < length(OLD.hashes)
             OR substring(NEW.hashes FROM 1 FOR length(OLD.hashes)) <> OLD.hashes THEN
            RAISE EXCEPTION 'tlog_tiles: a tile may only grow';
          END IF;
          RETURN NEW;
        END $$""")
    op.execute("CREATE TRIGGER tlog_tiles_guard BEFORE UPDATE OR DELETE ON tlog_tiles "
               "FOR EACH ROW EXECUTE FUNCTION tlog_tiles_guard()")
    op.execute("""
        CREATE FUNCTION tlog_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN RAISE EXCEPTION '% is append-only: % refused', TG_TABLE_NAME, TG_OP; END $$""")
    for table in ("tlog_checkpoints",):
        op.execute(f"CREATE TRIGGER {table}_append_only BEFORE UPDATE OR DELETE ON {table} "
                   "FOR EACH ROW EXECUTE FUNCTION tlog_append_only()")
    op.execute("""
        CREATE FUNCTION tlog_checkpoints_grow() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
          IF NEW.size < COALESCE((SELECT MAX(size) FROM tlog_checkpoints), 0) THEN
            RAISE EXCEPTION 'tlog_checkpoints: a checkpoint never shrinks the tree';
          END IF;
          RETURN NEW;
        END $$""")
    op.execute("CREATE TRIGGER tlog_checkpoints_grow BEFORE INSERT ON tlog_checkpoints "
               "FOR EACH ROW EXECUTE FUNCTION tlog_checkpoints_grow()")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS tlog_checkpoints_append_only ON tlog_checkpoints")
        op.execute("DROP TRIGGER IF EXISTS tlog_checkpoints_grow ON tlog_checkpoints")
        op.execute("DROP TRIGGER IF EXISTS tlog_tiles_guard ON tlog_tiles")
        for fn in ("tlog_checkpoints_grow", "tlog_append_only", "tlog_tiles_guard"):
            op.execute(f"DROP FUNCTION IF EXISTS {fn}()")
    else:
        for name in ("tlog_tiles_no_delete", "tlog_tiles_extend_only",
                     "tlog_checkpoints_no_update", "tlog_checkpoints_no_delete", "tlog_checkpoints_grow"):
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
    for table in ("tlog_checkpoints", "tlog_certificate_entries", "tlog_tiles"):
        op.drop_table(table)
