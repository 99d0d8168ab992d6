"""Who may change state through the panel: the service's one ``protocols.access.AccessPolicy``.

Loopback, ``access.allow`` or the shared secret, as for OpenIGTLink commands. A browser that presents the
secret once (``POST /api/login``) gets a session cookie that stands for it (see server.py), so the secret is
not sent again and never stored in the page.
"""

from __future__ import annotations

import secrets


def new_token() -> str:
    return secrets.token_urlsafe(32)
