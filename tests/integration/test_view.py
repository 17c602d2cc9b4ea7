"""``cic-swarm view``: a Foxglove WebSocket server on loopback; a client speaking the Foxglove WebSocket protocol
(``foxglove.sdk.v1``) gets every derived channel advertised, subscribes, and receives the live run's data."""

from __future__ import annotations

import asyncio
import json
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import websockets

from cic_swarm.record.replay import ReplayConfig, replay
from cic_swarm.record.view import CHANNELS
from cic_swarm.transport.keys import Keys
from cic_swarm.transport.zenoh_bus import BusConfig, ZenohBus, free_port, loopback_endpoint
from tests.integration.test_record_sim import sim_record

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk's name of the Foxglove WebSocket protocol (ws-protocol: foxglove.websocket.v1)


async def _advertised(ws: Any, timeout_s: float) -> dict[str, dict[str, Any]]:
    channels: dict[str, dict[str, Any]] = {}
    async with asyncio.timeout(timeout_s):
        while set(channels) != set(CHANNELS):
            msg = await ws.recv()
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc["op"] == "advertise":
                    channels.update({c["topic"]: c for c in doc["channels"]})
    return channels


async def _client(url: str, start_replay: Any) -> tuple[dict[str, dict[str, Any]], dict[str, list[bytes]]]:
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels = await _advertised(ws, 10.0)
        subs = {i: c["topic"] for i, c in enumerate(channels.values())}
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()],
                }
            )
        )
        start_replay()
        got: dict[str, list[bytes]] = {t: [] for t in CHANNELS}
        async with asyncio.timeout(60.0):
            while any(not v for v in got.values()) or len(got["/metrics/error"]) < 5:
                msg = await ws.recv()
                if (
                    isinstance(msg, bytes) and msg[0] == 0x01
                ):  # message data: op, subscription, log time, payload
                    sub_id, _log_ns = struct.unpack_from("<IQ", msg, 1)
                    got[subs[sub_id]].append(msg[13:])
        return channels, got


def test_view_advertises_the_derived_channels_and_streams_a_live_run(tmp_path: Path) -> None:
    recording = sim_record(tmp_path, "paper-cic-5x5-inverse", 3.0)
    endpoint, port = loopback_endpoint(), free_port()
    with ZenohBus(BusConfig(mode="router", listen=(endpoint,))) as router:
        view = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cic_swarm.cli",
                "view",
                "--connect",
                endpoint,
                "--run",
                "live",
                "--port",
                str(port),
                "--duration",
                "120",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        player: list[threading.Thread] = []

        def start_replay() -> None:
            def play() -> None:
                with ZenohBus(BusConfig(mode="client", connect=(endpoint,))) as bus:
                    replay(bus, ReplayConfig(recording, speed=2.0, run="live"))

            player.append(threading.Thread(target=play, daemon=True))
            player[0].start()

        try:
            assert not router.wait_roster({Keys("live").monitor_token("view")}, 60.0), (
                "the view did not come up"
            )
            channels, got = asyncio.run(_client(f"ws://127.0.0.1:{port}", start_replay))
        finally:
            view.send_signal(signal.SIGTERM)
            out, _ = view.communicate(timeout=15)
            for t in player:
                t.join(30)
    assert f"ws://127.0.0.1:{port}" in out
    for topic, schema in CHANNELS.items():
        c = channels[topic]
        assert (c["schemaName"], c["encoding"]) == (schema.name, schema.message_encoding), topic
    assert channels["/scene"]["schemaEncoding"] == "protobuf"
    errors = [json.loads(b) for b in got["/metrics/error"]]
    assert all(len(e["error"]) == 5 and e["max"] == max(e["error"]) for e in errors)
    ts = [e["t"] for e in errors]
    assert ts == sorted(ts) and ts[0] >= 0.0
    nees = json.loads(got["/metrics/nees"][-1])
    assert len(nees["nees"]) == 5 and nees["dof"] == 20
