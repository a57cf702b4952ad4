"""The certificate lifecycle: request models, the signed payload, storage of certificate rows, and the service
that admits, recertifies, revokes, lists and shows certificates (on top of the gate, certs, ledger and policy).
"""
