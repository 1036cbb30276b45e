"""Editor service figures over REST: the service in its own process (uvicorn), the clients here."""

from __future__ import annotations

import asyncio
import base64
import os
import socket
import subprocess
import sys
import time

import cv2
import httpx
import numpy as np

from tests.editor_service.test_backends import make_request

TARGETS = {"edit_rest_per_s": (">=", 300.0), "edit_rest_ms.p99": ("<=", 50.0)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _body() -> dict:
    png = base64.b64encode(cv2.imencode(".png", np.full((320, 320, 3), 128, np.uint8))[1].tobytes()).decode()
    data = make_request("same_ahead", "sudden_brake").model_dump(mode="json")
    data["bev"] |= {"png_base64": png, "width_px": 320, "height_px": 320}
    return data


async def _closed_loop(url: str, body: dict, clients: int, total: int) -> float:
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=httpx.Limits(max_connections=clients)) as c:
        counter = iter(range(total))

        async def worker() -> None:
            for k in counter:
                r = await c.post("/edit", json=body | {"request_id": f"b-{k}"})
                r.raise_for_status()

        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(clients)))
        return total / (time.perf_counter() - start)


async def _open_loop(url: str, body: dict, rate: float, total: int) -> list[float]:
    latencies: list[float] = []
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=httpx.Limits(max_connections=64)) as c:

        async def one(k: int) -> None:
            start = time.perf_counter()
            r = await c.post("/edit", json=body | {"request_id": f"o-{k}"})
            r.raise_for_status()
            latencies.append((time.perf_counter() - start) * 1e3)

        tasks = []
        t0 = time.perf_counter()
        for k in range(total):
            await asyncio.sleep(max(0.0, t0 + k / rate - time.perf_counter()))
            tasks.append(asyncio.create_task(one(k)))
        await asyncio.gather(*tasks)
    return latencies


def run(quick: bool = False) -> dict[str, float]:
    port = _free_port()
    env = dict(os.environ, VILTA_EDITOR_BACKEND="scripted")
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "editor_service.app:app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
            "--no-access-log",
        ],
        env=env,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        body = _body()
        asyncio.run(_closed_loop(url, body, 8, 50))  # warm-up
        per_s = asyncio.run(_closed_loop(url, body, 32, 200 if quick else 1000))
        latencies = asyncio.run(_open_loop(url, body, 100.0, 100 if quick else 500))
    finally:
        server.terminate()
        server.wait(timeout=10)
    return {
        "edit_rest_per_s": per_s,
        "edit_rest_ms.p50": float(np.percentile(latencies, 50)),
        "edit_rest_ms.p99": float(np.percentile(latencies, 99)),
    }
