"""Helpers of the dashboard tests: a scripted worker speaking HTTP, a synthetic reward, a gait GIF,
and a campaign filled through the API (any httpx-compatible client: a TestClient or an httpx.Client
on a live server)."""

from __future__ import annotations

import base64
import io
import math
import re
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.schemas import EVALUATOR_KINDS as EVERY_EVALUATOR  # helpers' campaigns admit every kind

#: A fixed optimum of the synthetic reward in the paper's morphology space.
OPTIMUM = np.array([1.15, 0.95, 1.25])


def reward_of(morphology: list[float], controller_u: float, trial: int) -> float:
    """A smooth synthetic reward: best near :data:`OPTIMUM`, improving with the trial index."""
    m = np.asarray(morphology, dtype=float)
    shape = 2.0 * math.exp(-float(np.sum(((m - OPTIMUM) / 0.25) ** 2)))
    tuning = 1.0 - 0.7 * math.exp(-trial / 4.0) - 0.15 * abs(controller_u - 0.6)
    return round(0.2 + shape * tuning, 6)


def controller_at(settings: dict[str, Any], u: float) -> list[float]:
    """A controller at fraction ``u`` of each range of the campaign's controller space."""
    return [p["low"] + u * (p["high"] - p["low"]) for p in settings["controller_space"]]


@dataclass
class ScriptedWorker:
    """A worker that claims robots and posts trials over HTTP, as a daemon would.

    When nothing is ready it runs ``plan`` (the in-process app's planner pass: no planner thread runs
    there) and claims again if that proposed a wafer; against a live server (whose planner thread
    proposes the next wafer shortly after the last robot completes) it polls for up to ``wait_s``.
    """

    client: Any
    token: str
    name: str = "scripted-worker"
    plan: Callable[[], int] | None = None
    wait_s: float = 0.0
    grant: dict[str, Any] | None = None
    #: The evaluator kind it claims as (the campaign must admit it).
    evaluator: str = "sim"
    #: Provenance of its trials (default: ``sim`` for a sim worker, a stand's ``real`` otherwise); a
    #: stand's driver that runs the simulator first posts ``{"kind": "sim", ...}`` on its claim.
    provenance: dict[str, Any] | None = None
    posted: int = 0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def claim(self, campaign_id: int) -> dict[str, Any] | None:
        r = self.client.post(
            "/api/v1/claims",
            json={"worker_name": self.name, "campaign_id": campaign_id, "evaluator": self.evaluator},
            headers=self.headers,
        )
        if r.status_code == 204:
            if self.plan is not None and self.plan():
                return self.claim(campaign_id)
            if self.wait_s > 0:
                deadline = time.monotonic() + self.wait_s
                while r.status_code == 204 and time.monotonic() < deadline:
                    time.sleep(0.05)
                    r = self.client.post(
                        "/api/v1/claims",
                        json={
                            "worker_name": self.name,
                            "campaign_id": campaign_id,
                            "evaluator": self.evaluator,
                        },
                        headers=self.headers,
                    )
            if r.status_code == 204:
                return None
        assert r.status_code == 201, r.text
        self.grant = r.json()
        self.posted = len(self.grant["trials"])
        return self.grant

    def post_trial(self) -> dict[str, Any]:
        assert self.grant is not None
        u = float(self.rng.uniform(0.2, 0.9))
        index = self.posted
        body = {
            "epoch": self.grant["epoch"],
            "trial_id": str(uuid.uuid4()),
            "index": index,
            "controller": controller_at(self.grant["campaign"], u),
            "reward": reward_of(self.grant["robot"]["morphology"], u, index),
            "phase": "init" if index < self.grant["campaign"]["n_init_controllers"] else "bo",
            "provenance": self.provenance
            or (
                {"kind": "sim", "config_hash": "dashboard-test"}
                if self.evaluator == "sim"
                else {"kind": "real", "station": "stand-1", "operator": "A. Liao"}
            ),
            "metrics": {"dx": 0.1 * index},
            "wall_s": 0.01,
        }
        r = self.client.post(
            f"/api/v1/claims/{self.grant['claim_id']}/trials", json=body, headers=self.headers
        )
        assert r.status_code == 201, r.text
        self.posted += 1
        return r.json()

    def complete(self) -> dict[str, Any]:
        assert self.grant is not None
        r = self.client.post(
            f"/api/v1/claims/{self.grant['claim_id']}/complete",
            json={"epoch": self.grant["epoch"]},
            headers=self.headers,
        )
        assert r.status_code == 200, r.text
        self.grant = None
        return r.json()

    def tune(self, campaign_id: int, trials: int) -> dict[str, Any] | None:
        """Claim one robot, post ``trials`` trials, complete it. ``None`` when nothing is ready."""
        if self.claim(campaign_id) is None:
            return None
        for _ in range(trials):
            self.post_trial()
        return self.complete()


def gait_gif(frames: int = 6, size: tuple[int, int] = (96, 72)) -> bytes:
    """A small animated GIF of a stick hexapod stepping (Pillow)."""
    from PIL import Image, ImageDraw

    images = []
    w, h = size
    for k in range(frames):
        img = Image.new("P", size, 0)
        img.putpalette([248, 250, 252, 30, 64, 175, 234, 88, 12] + [0] * (256 * 3 - 9))
        d = ImageDraw.Draw(img)
        d.ellipse([w * 0.3, h * 0.38, w * 0.7, h * 0.58], outline=1, width=2)
        phase = 2 * math.pi * k / frames
        for leg in range(3):
            x = w * (0.36 + 0.14 * leg)
            for side, sign in ((h * 0.4, -1), (h * 0.56, 1)):
                swing = 6 * math.sin(phase + math.pi * (leg % 2) + (sign > 0) * math.pi)
                d.line([x, side, x + swing, side + sign * h * 0.28], fill=2, width=2)
        images.append(img)
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=120, loop=0)
    return buf.getvalue()


def gait_body(data: bytes | None = None, media_type: str = "image/gif") -> dict[str, str]:
    """A gait upload body."""
    return {"media_type": media_type, "data_base64": base64.b64encode(data or gait_gif()).decode()}


def campaign_body(**overrides: Any) -> dict[str, Any]:
    """A small campaign: K=5, 4 wafers, 8 trials per robot, auto-fabricated."""
    body: dict[str, Any] = {
        "name": "dashboard test",
        "strategy": "hpc-bbo-contextual",
        "wafer_capacity": 5,
        "wafer_budget": 4,
        "trials_per_robot": 8,
        "n_init_controllers": 2,
        "seed": 3,
        "auto_fabricate": True,
        "lease_s": 60.0,
        "max_attempts": 3,
        "evaluators": list(EVERY_EVALUATOR),
        "results_fidelity": "any",  # their workers post simulated trials: every trial counts
    }
    body.update(overrides)
    return body


def sign_in(client: Any, token: str, *, read_only: bool = False) -> str:
    """Sign a client in; returns the session's CSRF token (read from the campaign list page)."""
    r = client.post("/dashboard/login", json={"token": token, "read_only": read_only})
    assert r.status_code == 200, r.text
    page = client.get("/dashboard/")
    assert page.status_code == 200, page.text
    found = re.search(r'<meta name="csrf-token" content="([^"]+)">', page.text)
    assert found, "no CSRF meta tag"
    return found.group(1)


def staff_poster(dash: Any) -> Callable[[str, dict[str, Any]], Any]:
    """Sign ``dash``'s client in as staff; ``post(path, body)`` then sends a JSON POST with the CSRF
    header."""
    csrf = sign_in(dash.client, dash.tokens["staff"])

    def post(path: str, body: dict[str, Any]) -> Any:
        return dash.client.post(path, json=body, headers={"X-CSRF-Token": csrf})

    return post


def wafers_of(client: Any, campaign_id: int, token: str) -> list[dict[str, Any]]:
    """The campaign's wafers through the API."""
    r = client.get(f"/api/v1/campaigns/{campaign_id}/wafers", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 200, r.text
    return r.json()["items"]
