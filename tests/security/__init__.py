"""Reliability and security tests (issue 5): hostile input, auth matrix, secrets, storage faults, schemathesis."""
