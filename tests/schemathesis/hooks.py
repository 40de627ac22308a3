"""Schemathesis hooks for scheimd.

An Idempotency-Key names one logical request: a client makes a fresh one (a UUID) for each,
and reuses it only to retry that same request. The generators would otherwise repeat a key
across different bodies, which the server rightly refuses (422, as the IETF idempotency-key
draft asks). The header's own rules are tested in the Rust suite (tests/sweep_e2e.rs)."""
import uuid

import schemathesis


@schemathesis.hook
def before_call(ctx, case, **kwargs):
    if case.headers and "Idempotency-Key" in case.headers:
        case.headers["Idempotency-Key"] = str(uuid.uuid4())
