"""The views, live: a Foxglove WebSocket server (foxglove-sdk) inside the recorder process, which sees every message.

Open Foxglove, "Open connection", Foxglove WebSocket, `ws://127.0.0.1:<port>`. The server listens on loopback
unless told otherwise. foxglove-sdk (0.30) speaks the Foxglove WebSocket protocol under the subprotocol name
`foxglove.sdk.v1` (the same protocol as `foxglove.websocket.v1`, renamed): current Foxglove apps connect;
clients that offer only `foxglove.websocket.v1` are refused at the handshake.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from recordings.mcap_io import View

DEFAULT_PORT = 8765  # Foxglove's default


class LiveError(Exception):
    """The live server could not start (port in use, foxglove-sdk missing); the message is one line."""


class LiveViews:
    """A Foxglove WebSocket server with one channel per view topic, advertised from the start.

    `publish` never blocks: the SDK keeps a bounded backlog per client and drops its oldest data messages
    for a client that cannot keep up, so a slow viewer never slows the recording or the run.
    """

    def __init__(self, channels: Iterable[tuple[str, str, bytes, str, str]], port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", name: str = "plume-cosim") -> None:
        try:
            import foxglove  # noqa: PLC0415  (only a recorder serving live views needs it)
        except ImportError as e:
            raise LiveError(f"the live view needs foxglove-sdk ({e})") from None
        self._ctx = foxglove.Context()  # our own: nothing else in the process logs to these channels
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except RuntimeError as e:
            raise LiveError(f"cannot serve the live view on {host}:{port}: {e}") from None
        self.host, self.port = host, self._server.port
        self._channels = {topic: foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding=schema_encoding,
                                                                                 data=schema),
                                                  message_encoding=message_encoding, context=self._ctx)
                          for topic, name, schema, schema_encoding, message_encoding in channels}

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def publish(self, view: View) -> None:
        """Send one view to every subscribed client (log time: the view's simulation time)."""
        ch = self._channels.get(view.topic)
        if ch is not None:
            ch.log(view.data, log_time=view.log_time_ns)

    def close(self) -> None:
        """Stop the server (clients see the connection close). Idempotent."""
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> LiveViews:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
