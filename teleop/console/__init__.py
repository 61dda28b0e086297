"""The operator console: the paper's visualiser and the operator's controls as a local page.

`teleop run` serves it (``[console]``, on 127.0.0.1:8765 by default) and prints its URL with
the per-start token. Modules: `server` (HTTP + WebSocket, the security checks, the
broadcast), `snapshot` (what the page shows, read cheaply from the service), `actions` (the
operator actions beyond halt/resume/reset, the ``/operator`` record, the start), `token`
(the token and its 0600 file), ``static/`` (the page: one HTML, one JS, one CSS file).
See docs/console.md.
"""
