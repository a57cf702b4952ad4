"""The admission gate: exact PDC feasibility, Z3 confirmation, UNSAT cores and repair hints."""
