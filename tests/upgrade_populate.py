"""Populate a fresh SQLite database through the fabloop code this script runs with (a revision's era).

Not a test: ``tests/upgrade_fixtures.py`` copies this file into a ``git archive`` of the commit at which a
schema revision was head, runs it there (``python upgrade_populate.py DB META``) so that the rows are
written by that era's service, then dumps them as the revision's fixture. It therefore speaks only what
every era speaks: the ``/api/v1`` routes, ``service.auth.create_token`` for the first admin token, the
app's reaper and (when the era has one) planner, a fake clock, and the dashboard routes when the era has
a dashboard. Features an era lacks (token expiry before 0003, the dashboard before 0002, evaluator
policies before 0005, fabrication settings and purchase orders before 0006) are skipped.

The lab it builds: campaigns in every state (proposed, ordered, fabricated with a defect, testing with
done / failed / released / lapsed-and-reaped / needs-attention robots, one lapsed unreaped claim and one
live claim, a wafer cancelled, cancelled, complete with a gait image and a Table I, imported from an
export, and one mid-way through its second wafer for the upgraded campaign to go on with), sim and real
trials with metrics and provenance, tokens of every role (one revoked, one expiring when the era can),
dashboard sessions. META receives the plaintext secrets and what the API said at the end.
"""

from __future__ import annotations

import json
import struct
import sys
import uuid
import zlib
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

#: The fake clock's start: every timestamp of a fixture is this plus whole seconds.
START = datetime(2026, 12, 1, 9, 0, tzinfo=UTC)
LEASE_S = 60.0


def tiny_png(width: int = 8, height: int = 6) -> bytes:
    """A valid grey PNG built by hand (no imaging library needed by any era)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    raw = b"".join(b"\x00" + bytes((x * 30 + y * 10) % 256 for x in range(width)) for y in range(height))
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


class Lab:
    """The app of this era on ``db_path`` with a fake clock, driven over HTTP."""

    def __init__(self, db_path: Path) -> None:
        from fastapi.testclient import TestClient

        from service.clock import FakeClock
        from service.config import Settings
        from service.main import create_app
        from service.migrate import upgrade

        self.url = f"sqlite:///{db_path}"
        upgrade(self.url)
        options: dict[str, Any] = {"database_url": self.url, "reaper_enabled": False}
        if "planner_enabled" in Settings.model_fields:
            options["planner_enabled"] = False
        self.clock = FakeClock(START)
        self.app = create_app(Settings(**options), clock=self.clock)
        self.client = TestClient(self.app)
        self.client.__enter__()
        self.tokens: dict[str, dict[str, Any]] = {}
        self.features = {
            "dashboard": _has_module("service.dashboard"),
            "token_expiry": _token_expiry(),
            "evaluators": _has_field("CampaignCreate", "evaluators"),
            "fabrication_settings": _has_field("CampaignCreate", "nominal_dimensions_mm"),
            "po": _has_field("WaferOrder", "po"),
            "results_fidelity": _has_field("CampaignCreate", "results_fidelity"),
        }

    # ------------------------------------------------------------------ plumbing

    def call(self, method: str, path: str, role: str = "staff", body: Any = None, expect: int = 200) -> Any:
        r = self.client.request(
            method,
            f"/api/v1{path}",
            json=body,
            headers={"Authorization": f"Bearer {self.tokens[role]['secret']}"},
        )
        if r.status_code != expect:
            raise AssertionError(f"{method} {path} as {role}: {r.status_code} (expected {expect}) {r.text}")
        return r.json() if r.content else None

    def advance(self, seconds: float) -> None:
        self.clock.advance(seconds)

    def reap(self) -> int:
        return int(self.app.state.reaper.run_once())

    def plan(self) -> None:
        planner = getattr(self.app.state, "planner", None)
        if planner is not None:  # eras before the planner proposed the next wafer at once
            planner.run_once()

    # ------------------------------------------------------------------ tokens

    def bootstrap_admin(self) -> None:
        from service import auth
        from service.schemas import Role

        ctx = self.app.state.ctx
        secret = ctx.db.write(
            lambda s: auth.create_token(s, role=Role.ADMIN, name="admin", now=self.clock.now())[1]
        )
        self.tokens["admin"] = {"secret": secret, "role": "admin", "revoked": False}

    def token(self, key: str, role: str, *, expires_in_days: int | None = None) -> None:
        body: dict[str, Any] = {"role": role, "name": key}
        if expires_in_days is not None:
            body["expires_in_days"] = expires_in_days
        t = self.call("POST", "/tokens", "admin", body, expect=201)
        self.tokens[key] = {"secret": t["token"], "role": role, "revoked": False, "id": t["id"]}
        if expires_in_days is not None:
            self.tokens[key]["expires_in_days"] = expires_in_days

    def revoke(self, key: str) -> None:
        self.call("POST", f"/tokens/{self.tokens[key]['id']}/revoke", "admin")
        self.tokens[key]["revoked"] = True

    # ------------------------------------------------------------------ campaigns and the worker protocol

    def campaign(self, name: str, **overrides: Any) -> int:
        body: dict[str, Any] = {
            "name": name,
            "strategy": "hpc-bbo-contextual",
            "wafer_capacity": 2,
            "wafer_budget": 2,
            "trials_per_robot": 3,
            "n_init_controllers": 1,
            "seed": 5,
            "auto_fabricate": False,
            "lease_s": LEASE_S,
            "max_attempts": 3,
        }
        if self.features["evaluators"]:  # this lab's one worker runs every campaign, as before policies
            body["evaluators"] = ["sim", "manual", "command"]
        if self.features["results_fidelity"]:  # its worker posts simulated trials, which count
            body["results_fidelity"] = "any"
        body.update(overrides)
        return int(self.call("POST", "/campaigns", "staff", body, expect=201)["id"])

    def wafers(self, campaign_id: int) -> list[dict[str, Any]]:
        return list(self.call("GET", f"/campaigns/{campaign_id}/wafers")["items"])

    def last_wafer(self, campaign_id: int) -> dict[str, Any]:
        return self.wafers(campaign_id)[-1]

    def claim(self, campaign_id: int, role: str = "worker", name: str = "rig-1") -> dict[str, Any]:
        return dict(
            self.call("POST", "/claims", role, {"worker_name": name, "campaign_id": campaign_id}, expect=201)
        )

    def post(self, grant: dict[str, Any], index: int, role: str = "worker") -> None:
        space = grant["campaign"]["controller_space"]
        u = ((index * 7 + grant["robot"]["slot"] * 3) % 10) / 10
        controller = [p["low"] + u * (p["high"] - p["low"]) for p in space]
        reward = round(sum(grant["robot"]["morphology"]) + 0.25 * index - 0.5 * u, 6)
        phase = "init" if index < grant["campaign"]["n_init_controllers"] else "bo"
        body = {
            "epoch": grant["epoch"],
            "trial_id": str(uuid.UUID(int=grant["robot"]["id"] * 1000 + index + 1)),
            "index": index,
            "controller": controller,
            "reward": reward,
            "phase": phase,
            "provenance": {"kind": "sim", "config_hash": f"cfg-{grant['campaign']['id']}"},
            "metrics": {"dx": reward, "dy": -0.1 * index, "final_height": 0.12},
            "wall_s": 1.5 + index,
        }
        self.call("POST", f"/claims/{grant['claim_id']}/trials", role, body, expect=201)

    def tune(self, grant: dict[str, Any], role: str = "worker") -> None:
        for i in range(len(grant["trials"]), grant["campaign"]["trials_per_robot"]):
            self.post(grant, i, role)
        self.call("POST", f"/claims/{grant['claim_id']}/complete", role, {"epoch": grant["epoch"]})

    def run(self, campaign_id: int, *, robots: int | None = None) -> None:
        """Tune ready robots of the campaign (all, or ``robots`` of them), planning when none is ready."""
        tuned = 0
        while robots is None or tuned < robots:
            r = self.client.post(
                "/api/v1/claims",
                json={"worker_name": "rig-1", "campaign_id": campaign_id},
                headers={"Authorization": f"Bearer {self.tokens['worker']['secret']}"},
            )
            if r.status_code == 204:
                before = len(self.wafers(campaign_id))
                self.plan()
                if len(self.wafers(campaign_id)) == before:
                    return
                continue
            assert r.status_code == 201, r.text
            self.tune(r.json())
            tuned += 1

    def import_campaign(self, document: dict[str, Any]) -> tuple[int, str]:
        """Import an export; the 0001 era's exporter wrote robot events without their wafer, which its
        importer refused: those events are imported without their robot (said in the fixture's notes)."""
        r = self.client.post(
            "/api/v1/campaigns/import",
            json=document,
            headers={"Authorization": f"Bearer {self.tokens['staff']['secret']}"},
        )
        if r.status_code == 201:
            return int(r.json()["id"]), "imported as exported"
        assert r.status_code == 422 and "event of unknown robot" in r.text, r.text
        loose = [e for e in document["events"] if e["slot"] is not None and e["wafer_index"] is None]
        for e in loose:
            e["slot"] = None
        r = self.client.post(
            "/api/v1/campaigns/import",
            json=document,
            headers={"Authorization": f"Bearer {self.tokens['staff']['secret']}"},
        )
        assert r.status_code == 201, r.text
        return int(
            r.json()["id"]
        ), f"{len(loose)} robot events without their wafer imported without their robot"

    # ------------------------------------------------------------------ the lab

    def build(self) -> dict[str, Any]:
        self.bootstrap_admin()
        self.token("staff", "staff")
        self.token("worker", "worker")
        self.token("worker_b", "worker")
        self.token("former_staff", "staff")
        if self.features["token_expiry"]:
            self.token("contractor", "worker", expires_in_days=365)
        c: dict[str, int] = {}
        notes: dict[str, str] = {}

        c["complete"] = self.campaign("complete", auto_fabricate=True, seed=11)
        self.run(c["complete"])
        c["next_wafer"] = self.campaign("next-wafer", auto_fabricate=True, wafer_budget=3, seed=12)
        self.run(c["next_wafer"], robots=3)  # wafer 0 whole, one robot of wafer 1

        c["proposed"] = self.campaign("proposed", seed=13)
        fabrication: dict[str, Any] = {}
        if self.features["fabrication_settings"]:  # a lab's own robot size and fab precision
            fabrication = {
                "nominal_dimensions_mm": {"leg_scale_front": 4.2, "leg_scale_mid": 4.0},
                "fabrication_precision_mm": 0.005,
            }
        c["ordered"] = self.campaign("ordered", seed=14, **fabrication)
        order: dict[str, Any] = {"notes": "PO 4711"}
        if self.features["po"]:
            order = {"notes": "fab run 17", "po": "PO-4711"}
        self.call("POST", f"/wafers/{self.last_wafer(c['ordered'])['id']}/order", body=order)
        c["fabricated"] = self.campaign("fabricated-with-defect", wafer_capacity=3, seed=15)
        w = self.last_wafer(c["fabricated"])
        self.call("POST", f"/wafers/{w['id']}/order")
        self.call(
            "POST",
            f"/wafers/{w['id']}/fabricated",
            body={"defective_slots": [2], "notes": "slot 2 leg snapped"},
        )
        first = self.last_wafer(c["fabricated"])["robots"][0]
        self.call(
            "POST",
            f"/robots/{first['id']}/trials",
            body={
                "trial_id": str(uuid.UUID(int=900_001)),
                "controller": [
                    p["low"] for p in self.call("GET", f"/campaigns/{c['fabricated']}")["controller_space"]
                ],
                "reward": 0.42,
                "phase": "init",
                "operator": "A. Tester",
                "station": "stand-2",
                "metrics": {"dx": 0.42},
                "notes": "first real run",
            },
            expect=201,
        )
        c["wafer_cancelled"] = self.campaign("wafer-cancelled", wafer_budget=3, seed=16)
        w = self.last_wafer(c["wafer_cancelled"])
        self.call("POST", f"/wafers/{w['id']}/order")
        self.call("POST", f"/wafers/{w['id']}/cancel", body={"reason": "fab line down"})
        self.plan()

        c["cancelled"] = self.campaign("cancelled", auto_fabricate=True, seed=17)
        g = self.claim(c["cancelled"])
        self.post(g, 0)
        self.call("POST", f"/claims/{g['claim_id']}/complete", body={"epoch": g["epoch"]}, role="worker")
        self.call("POST", f"/campaigns/{c['cancelled']}/cancel")

        # testing: every robot state a wafer under test can hold
        c["testing"] = self.campaign("testing", wafer_capacity=8, max_attempts=2, seed=18)
        w = self.last_wafer(c["testing"])
        self.call("POST", f"/wafers/{w['id']}/order")
        self.call("POST", f"/wafers/{w['id']}/fabricated")
        self.tune(self.claim(c["testing"]))  # done
        g = self.claim(c["testing"], "worker_b", "rig-2")
        self.post(g, 0, "worker_b")
        self.call(
            "POST",
            f"/claims/{g['claim_id']}/release",
            "worker_b",
            {"epoch": g["epoch"], "reason": "leg motor burnt", "failed": True},
        )  # failed
        g = self.claim(c["testing"])
        self.call(
            "POST", f"/claims/{g['claim_id']}/release", "worker", {"epoch": g["epoch"], "reason": "shutdown"}
        )
        for _ in range(8):  # lapsed and reaped until one robot has spent its attempts
            g = self.claim(c["testing"], "worker_b", "rig-2")
            self.post(g, len(g["trials"]), "worker_b")
            self.advance(LEASE_S + 1)
            assert self.reap() == 1
            robots = self.last_wafer(c["testing"])["robots"]
            if any(r["status"] == "needs_attention" for r in robots):
                break
        else:
            raise AssertionError("no robot reached needs_attention")
        lapsed = self.claim(c["testing"], "worker_b", "rig-2")
        self.post(lapsed, len(lapsed["trials"]), "worker_b")
        self.advance(LEASE_S + 1)  # its lease lapses; nobody reaps it before the fixture is taken
        live = self.claim(c["testing"], "worker", "rig-1")
        self.post(live, len(live["trials"]))
        self.advance(10)
        self.call("POST", f"/claims/{live['claim_id']}/heartbeat", "worker", {"epoch": live["epoch"]})

        if self.features["dashboard"]:
            best = self.call("GET", f"/campaigns/{c['complete']}")["best"]
            import base64

            png = base64.b64encode(tiny_png()).decode()
            self.call(
                "PUT",
                f"/robots/{best['robot_id']}/gait",
                "worker",
                {"media_type": "image/png", "data_base64": png},
            )
            done = [
                r["id"] for wf in self.wafers(c["complete"]) for r in wf["robots"] if r["status"] == "done"
            ][:2]
            self.call(
                "PUT",
                f"/campaigns/{c['complete']}/cross-evaluation",
                "staff",
                {"robot_ids": done, "rewards": [[1.0, 0.5], [0.25, 0.75]], "notes": "Table I"},
            )

        document = self.call("GET", f"/campaigns/{c['complete']}/export")
        c["imported"], notes["import"] = self.import_campaign(document)
        self.revoke("former_staff")

        sessions = []
        if self.features["dashboard"]:
            for key, read_only in (("staff", False), ("admin", True)):
                self.client.cookies.clear()
                r = self.client.post(
                    "/dashboard/login", json={"token": self.tokens[key]["secret"], "read_only": read_only}
                )
                assert r.status_code == 200, r.text
                ((name, value),) = dict(self.client.cookies).items()
                sessions.append({"token": key, "read_only": read_only, "cookie": name, "secret": value})
            self.client.cookies.clear()

        views = {key: _view(self.call("GET", f"/campaigns/{cid}")) for key, cid in c.items()}
        self.client.__exit__(None, None, None)
        return {
            "start": START.isoformat(),
            "now": self.clock.now().isoformat(),
            "features": self.features,
            "tokens": self.tokens,
            "campaigns": c,
            "views": views,
            "sessions": sessions,
            "claims": {"live": live["claim_id"], "lapsed": lapsed["claim_id"]},
            "notes": notes,
        }


def _view(campaign: dict[str, Any]) -> dict[str, Any]:
    best = campaign.get("best")
    return {
        "status": campaign["status"],
        "best": None if best is None else {"robot_id": best["robot_id"], "reward": best["reward"]},
        "counts": campaign.get("counts"),
    }


def _has_module(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def _token_expiry() -> bool:
    from service.schemas import TokenCreate

    return "expires_in_days" in TokenCreate.model_fields


def _has_field(model: str, field: str) -> bool:
    """Whether this era's request model ``service.schemas.<model>`` has ``field``."""
    from service import schemas

    return field in getattr(schemas, model).model_fields


def _only_this_tree() -> None:
    """Drop the editable install's import hooks, which would resolve a module this era lacks (such as
    ``service.dashboard`` before 0002) from the developer's work tree."""

    def editable(hook: Any) -> bool:
        module = getattr(hook, "__module__", "") or type(hook).__module__
        return str(module).startswith("__editable__")

    sys.meta_path[:] = [f for f in sys.meta_path if not editable(f)]
    sys.path_hooks[:] = [h for h in sys.path_hooks if not editable(h)]
    sys.path_importer_cache.clear()


def _check_imports(here: Path) -> None:
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("service", "optimizer", "fabloop", "workers", "sim"):
            origin = getattr(module, "__file__", None)
            if origin and not Path(origin).resolve().is_relative_to(here):
                raise SystemExit(f"refusing: {name} was imported from {origin}, outside {here}")


def main(argv: list[str]) -> None:
    db_path, meta_path = Path(argv[0]), Path(argv[1])
    here = Path(__file__).resolve().parent
    _only_this_tree()
    meta = Lab(db_path).build()
    _check_imports(here)
    meta_path.write_text(json.dumps(meta, indent=1, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1:])
