"""The append-only evidence ledger (SPEC §6): hash chain, storage, ingestion and audit."""
