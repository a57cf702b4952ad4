"""Dashboard sessions: the bearer token in a cookie, and CSRF tokens derived from it (SPEC §15).

The cookie holds the API token itself (HttpOnly, SameSite=Strict, Secure when served over TLS), so the
dashboard has exactly the API's roles and a revoked token is refused at once, with no session table.
Every state-changing form carries `csrf = HMAC-SHA256(token, "veriros-ui-csrf")`: a page of another site
cannot read it (the cookie is HttpOnly and the page is same-origin), and it is recomputed per request, so
several API processes agree on it without sharing a secret. The sign-in form, which has no token yet, uses a
double-submit value instead (a random cookie that the form must repeat).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

from starlette.requests import Request
from starlette.responses import Response

SESSION_COOKIE = "veriros_session"
SIGNIN_COOKIE = "veriros_signin"
COOKIE_PATH = "/ui"
SESSION_MAX_AGE_S = 12 * 3600


def csrf_for(token: str) -> str:
    """The CSRF value of a session token (hex HMAC; never reveals the token)."""
    return hmac.new(token.encode("utf-8"), b"veriros-ui-csrf", hashlib.sha256).hexdigest()


def csrf_ok(token: str, given: str | None) -> bool:
    """True when `given` is the session's CSRF value (constant-time comparison)."""
    return bool(given) and hmac.compare_digest(csrf_for(token), str(given))


def is_tls(request: Request) -> bool:
    """Whether the browser reached us over HTTPS (direct TLS; a proxy must pass the scheme through)."""
    return request.url.scheme == "https"


def set_session(response: Response, request: Request, token: str) -> None:
    response.set_cookie(SESSION_COOKIE, token, max_age=SESSION_MAX_AGE_S, path=COOKIE_PATH, httponly=True,
                        samesite="strict", secure=is_tls(request))


def clear_session(response: Response, request: Request) -> None:
    response.delete_cookie(SESSION_COOKIE, path=COOKIE_PATH, httponly=True, samesite="strict",
                           secure=is_tls(request))


def new_nonce() -> str:
    """A fresh double-submit value for the sign-in form."""
    return secrets.token_urlsafe(24)


def set_signin_nonce(response: Response, request: Request, nonce: str) -> None:
    """Set the sign-in form's double-submit value as a short-lived cookie (the form repeats it)."""
    response.set_cookie(SIGNIN_COOKIE, nonce, max_age=3600, path=COOKIE_PATH, httponly=True, samesite="strict",
                        secure=is_tls(request))


def signin_nonce_ok(request: Request, given: str | None) -> bool:
    cookie = request.cookies.get(SIGNIN_COOKIE)
    return bool(cookie) and bool(given) and hmac.compare_digest(str(cookie), str(given))


def same_origin(request: Request) -> bool:
    """A browser's Origin header, when sent, must be this server's own (a second line behind the CSRF token)."""
    origin = request.headers.get("origin")
    if origin is None or origin == "null":
        return origin is None
    host = request.headers.get("host", "")
    return origin in (f"http://{host}", f"https://{host}")
