"""The transparency log (SPEC §13): Merkle tree, checkpoints, tiles, witnesses and the monitor."""
