"""Helpers shared by the viewer benchmarks (bench_viewer, bench_soak): a loopback browser stand-in."""

from __future__ import annotations

import asyncio
import threading

import viser
import websockets


def hold_client(port: int, stop: threading.Event) -> None:
    """A browser stand-in: a websocket client on 127.0.0.1 that receives (and drops) the scene until ``stop``."""

    async def run() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None) as ws:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), timeout=0.2)
                except asyncio.TimeoutError:
                    pass

    asyncio.run(run())
