"""A static server of a viewer site on 127.0.0.1 that keeps a log of every request (method, path, status),
so that what the page asked for can be checked: nothing beyond the site."""

from __future__ import annotations

import functools
import http.server
import pathlib
import threading

from gsrecon.core.errors import InputDataError


class _Handler(http.server.SimpleHTTPRequestHandler):
    requests: list          # shared with the server that made the class

    def log_request(self, code="-", size="-"):
        self.requests.append({"method": self.command, "path": self.path, "status": int(code) if str(code).isdigit()
                              else code, "host": self.headers.get("Host", "")})

    def log_message(self, format, *args):     # noqa: A002 - the base class's name
        pass


class SiteServer:
    """``SiteServer(site, port)``: the site on ``http://127.0.0.1:PORT/`` (port 0: a free one), in a thread
    (:meth:`start`) or in the foreground (:meth:`serve_forever`); ``requests`` lists what it answered."""

    def __init__(self, site, port: int = 0):
        site = pathlib.Path(site)
        if not (site / "index.html").is_file():
            raise InputDataError(f"{site}: not a viewer site (no index.html); make one with `gsrecon viewer RUN "
                                 f"--out {site}`")
        self.requests: list[dict] = []
        handler = type("Handler", (_Handler,), {"requests": self.requests})
        try:
            self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port),
                                                         functools.partial(handler, directory=str(site)))
        except OSError as e:
            raise InputDataError(f"cannot serve on port {port}: {e}") from None
        self.port = self.httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/"
        self._thread: threading.Thread | None = None

    def start(self) -> "SiteServer":
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
