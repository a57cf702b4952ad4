"""The transparency log (SPEC §13): signed notes, checkpoints, the RFC 6962 Merkle tree, tiles and proofs."""
