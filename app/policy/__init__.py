"""The policy: evidence observations -> certificate status (SPEC §7). `rules` is pure; `worker` applies it."""
