"""What the live view (``evoslam run LOG --live PORT``) streams, as a client sees it.

A minimal Foxglove WebSocket client (RFC 6455 framing over a plain socket; the SDK's
``foxglove.sdk.v1`` subprotocol, as it refuses the older ``foxglove.websocket.v1``:
advertise, subscribe, binary message data) connects to the run's server, subscribes to
every channel and keeps every message; the last map the stream carried is decoded
(protobuf, the schema the server advertised) and drawn with the streamed path and loop
closures.

    python benchmarks/live_view.py [--log mit-csail] [--rate 20]

writes ``docs/results/real/live.png`` and prints the messages per channel. The test of the
live view (``tests/test_mapper.py``) uses the same client.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import socket
import struct
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "real" / "live.png"


class FoxgloveClient:
    """Connects, subscribes to every advertised channel, and collects (topic, log time [ns],
    payload) in a thread until :meth:`close`."""

    def __init__(self, port: int, channels: int, timeout: float = 20.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        if b" 101 " not in head.split(b"\r\n")[0]:
            raise ConnectionError(head.decode(errors="replace"))
        self.channels: dict[int, dict[str, Any]] = {}
        while len(self.channels) < channels:  # the server advertises what exists
            op, data = self._frame()
            if op == 1:
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    self.channels.update({c["id"]: c for c in msg["channels"]})
        subs = [{"id": n, "channelId": c} for n, c in enumerate(self.channels)]
        self._send(json.dumps({"op": "subscribe", "subscriptions": subs}).encode())
        self.topic_of = {n: self.channels[c]["topic"] for n, c in enumerate(self.channels)}
        self.messages: list[tuple[str, int, bytes]] = []
        self.stop = False
        self.thread = threading.Thread(target=self._collect, daemon=True)
        self.thread.start()

    def _read(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = self.sock.recv(n - len(out))
            if not chunk:
                raise ConnectionError("closed")
            out += chunk
        return out

    def _frame(self) -> tuple[int, bytes]:
        """One whole message: (opcode, payload), continuation frames joined."""
        data, first = b"", None
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            part = self._read(n)
            if mask:
                part = bytes(c ^ mask[i % 4] for i, c in enumerate(part))
            op = b0 & 0x0F
            if op in (9, 10):  # ping, pong
                continue
            first = op if first is None else first
            data += part
            if b0 & 0x80:
                return first, data

    def _send(self, payload: bytes, op: int = 1) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | op]) + (
            bytes([0x80 | n])
            if n < 126
            else bytes([0x80 | 126]) + struct.pack(">H", n)
            if n < 65536
            else bytes([0x80 | 127]) + struct.pack(">Q", n)
        )
        body = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
        self.sock.sendall(head + mask + body)

    def _collect(self) -> None:
        try:
            while not self.stop:
                op, data = self._frame()
                if op == 2 and data[0] == 1:  # message data: sub id, log time, payload
                    sub, t = struct.unpack("<IQ", data[1:13])
                    self.messages.append((self.topic_of[sub], t, data[13:]))
                elif op == 8:
                    return
        except (OSError, ConnectionError, struct.error):
            return

    def close(self) -> None:
        self.stop = True
        self.sock.close()
        self.thread.join(timeout=5)

    def by_topic(self) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = {t: [] for t in self.topic_of.values()}
        for topic, t, payload in list(self.messages):
            out[topic].append((t, payload))
        return out

    def decode(self, topic: str, payload: bytes) -> Any:
        """A message of ``topic`` decoded with the schema its channel advertised."""
        from mcap_protobuf.decoder import DecoderFactory

        c = next(c for c in self.channels.values() if c["topic"] == topic)
        data = c["schema"]
        schema = SimpleNamespace(
            id=c["id"],
            name=c["schemaName"],
            encoding=c.get("schemaEncoding", "protobuf"),
            data=base64.b64decode(data),
        )
        decoder = DecoderFactory().decoder_for("protobuf", schema)
        return decoder(payload)


def watch(log: Any, settings: dict[str, Any], rate: float | None, every: float = 0.5) -> Any:
    """``log`` through the live mapper with a live view and a client on it; returns (the
    client's messages by topic, the client, the run's Result)."""
    import evoslam
    from evoslam.io.live import LiveView

    view = LiveView(0, every=every)
    try:
        client = FoxgloveClient(view.port, channels=5)
        time.sleep(0.3)  # the server has the subscriptions before the first scan
        res = evoslam.replay(log, settings, rate, watch=view.scan)
        view.finish(res)
        time.sleep(0.5)
        client.close()
    finally:
        view.close()
    return client.by_topic(), client, res


def grid_image(msg: Any) -> tuple[np.ndarray, float, np.ndarray]:
    """A decoded foxglove.Grid as (rows, cols) uint8, cell size, origin."""
    cols = msg.column_count
    data = np.frombuffer(msg.data, np.uint8).reshape(-1, cols)
    return data, msg.cell_size.x, np.array([msg.pose.position.x, msg.pose.position.y])


def draw(topics: dict[str, list[tuple[int, bytes]]], client: FoxgloveClient, png: Path) -> None:
    """The last streamed map with the streamed path and closures, as a client shows them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, res, origin = grid_image(client.decode("/map", topics["/map"][-1][1]))
    path = client.decode("/trajectory", topics["/trajectory"][-1][1])
    xy = np.array([[p.position.x, p.position.y] for p in path.poses])
    rows, cols = data.shape
    fig, ax = plt.subplots(figsize=(8, 8))
    extent = (origin[0], origin[0] + cols * res, origin[1], origin[1] + rows * res)
    ax.imshow(data, cmap="gray", origin="lower", extent=extent, vmin=0, vmax=254)
    for _, payload in topics["/loop_closures"]:
        for e in client.decode("/loop_closures", payload).entities:
            p = [(q.x, q.y) for q in e.lines[0].points]
            ax.plot(*zip(*p, strict=True), color="tab:green", lw=0.6, alpha=0.6)
    ax.plot(xy[:, 0], xy[:, 1], color="tab:red", lw=0.8)
    counts = ", ".join(f"{t} {len(v)}" for t, v in topics.items())
    ax.set_title(f"as streamed to a Foxglove client: {counts}", fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main() -> None:
    import evoslam

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default="mit-csail")
    ap.add_argument("--rate", type=float, default=20.0)
    a = ap.parse_args()
    env = os.environ.get("EVOSLAM_DATA")
    data = Path(env) if env else ROOT.parent / "shared" / "datasets"
    log = evoslam.load_log(data / f"{a.log}.clf.gz")
    topics, client, _ = watch(log, {"seed": 1}, a.rate)
    for t, v in topics.items():
        print(f"{t}: {len(v)} messages")
    draw(topics, client, OUT)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
