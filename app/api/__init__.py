"""HTTP layer: thin routes, wire schemas, dependencies and the error table."""
