"""``make export``: a real edit log (real town-a encounters, edited by the editor's pipeline, written by
its store) as ScenarioNet SD scenarios, checked by MetaDrive's own ``sanity_check`` and read back."""

from __future__ import annotations

import asyncio
import json
import pickle
import subprocess
from pathlib import Path
from xml.etree import ElementTree

import gymnasium
import httpx
import numpy as np
import pytest

import actors  # noqa: F401  (registers vilta/Town-v0)
from actors.adversary.scene import build_request
from actors.driver import RouteFollower
from actors.town.world import layout_of
from editor_service.backends import make_backend
from editor_service.backends.openai_compat import OpenAIBackend
from editor_service.pipeline import run_edit
from editor_service.store import EditStore
from proto.edit import EditRequest, EditResponse
from services import export

ROOT = Path(__file__).resolve().parents[2]
METADRIVE_PYTHON = ROOT / ".venv-metadrive" / "bin" / "python"
EDITED = 3


def _encounters(n: int) -> list[EditRequest]:
    """The first encounter of each of the first town-a episodes that have one, as an actor builds it."""
    env = gymnasium.make("vilta/Town-v0", config={"map": "town-a"})
    world = env.unwrapped
    requests: list[EditRequest] = []
    for seed in range(40):
        env.reset(seed=seed)
        driver = RouteFollower(world)
        for _ in range(300):
            _, _, terminated, truncated, _ = env.step(driver.action())
            if terminated or truncated:
                break
            choice = world.adversary.choose()
            if choice is not None:
                request, _ = build_request(world, choice, request_id=f"actor-0/ep-{seed:06d}/enc-0")
                requests.append(request)
                break
        if len(requests) == n:
            return requests
    raise AssertionError(f"only {len(requests)} encounters in 40 episodes")


async def _edit_all(store: EditStore, requests: list[EditRequest]) -> None:
    scripted = make_backend("scripted")
    async with httpx.AsyncClient() as client:  # nothing listens on port 9: a fallback, as in training
        unreachable = OpenAIBackend(client, base_url="http://127.0.0.1:9/v1", model="m", retries=0)
        for request in requests[:EDITED]:
            store.add(request, await run_edit(request, scripted), transport="zenoh")
        store.add(requests[EDITED], await run_edit(requests[EDITED], unreachable), transport="zenoh")


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A run folder with an edit log of three edited encounters and one fallback."""
    run_dir = tmp_path_factory.mktemp("runs") / "exp-test-vilta-s0"
    asyncio.run(_edit_all(EditStore(log_path=run_dir / "edits.jsonl"), _encounters(EDITED + 1)))
    return run_dir


@pytest.fixture(scope="module")
def exported(run: Path) -> Path:
    assert export.main(["--run", str(run)]) == 0
    return run / "export" / "sd"


def _log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "edits.jsonl").read_text().splitlines()]


def test_every_edited_encounter_and_no_fallback_is_exported(run: Path, exported: Path) -> None:
    statuses = [record["response"]["status"] for record in _log(run)]
    assert statuses == ["edited"] * EDITED + ["fallback"]
    files = sorted(exported.glob("sd_vilta_v1_*.pkl"))
    assert len(files) == EDITED
    with (exported / "dataset_summary.pkl").open("rb") as file:
        assert sorted(pickle.load(file)) == [f.name for f in files]
    with (exported / "dataset_mapping.pkl").open("rb") as file:
        assert pickle.load(file) == {f.name: "" for f in files}


def test_round_trip_tracks_agree_to_float32(run: Path, exported: Path) -> None:
    layout = layout_of("town-a")
    for record in _log(run)[:EDITED]:
        request = EditRequest.model_validate(record["request"])
        response = EditResponse.model_validate(record["response"])
        with (exported / f"sd_vilta_v1_{export.scenario_name(request)}.pkl").open("rb") as file:
            scenario = pickle.load(file)
        meta = scenario["metadata"]
        now = meta["current_time_index"]
        assert now == len(request.ego_past) - 1 and scenario["length"] == now + request.horizon
        assert len(meta["ts"]) == scenario["length"] and meta["ts"][1] == np.float32(1 / request.fps)
        risky = scenario["tracks"]["risky"]["state"]
        past = np.stack([request.risky_past.x, request.risky_past.y], axis=1).astype(np.float32)
        final = np.stack([response.t_final.x, response.t_final.y], axis=1).astype(np.float32)
        np.testing.assert_array_equal(risky["position"][: now + 1, :2], past)
        np.testing.assert_array_equal(risky["position"][now:, :2], final)
        np.testing.assert_array_equal(risky["heading"][now:], np.float32(response.t_final.heading))
        ego = scenario["tracks"]["ego"]["state"]
        ego_past = np.stack([request.ego_past.x, request.ego_past.y], axis=1).astype(np.float32)
        np.testing.assert_array_equal(ego["position"][: now + 1, :2], ego_past)
        assert ego["valid"].all() and risky["valid"].all()
        for k, car in enumerate(request.nearby):
            state = scenario["tracks"][f"car-{k}"]["state"]
            assert not state["valid"][:now].any() and state["valid"][now:].all()
            np.testing.assert_array_equal(state["position"][now, :2], np.float32([car.x, car.y]))
        assert len(scenario["tracks"]) == 2 + len(request.nearby)
        assert meta["sdc_id"] == "ego" and meta["adversary_id"] == "risky" and meta["map"] == "town-a"
        assert (meta["maneuver"], meta["backend"], meta["source"]) == (
            request.maneuver,
            response.backend,
            run.name,
        )
        assert len(scenario["map_features"]) == len(layout.lanes)


def test_metadrive_sanity_check_passes(exported: Path) -> None:
    if not METADRIVE_PYTHON.is_file():
        pytest.skip("no .venv-metadrive: `make metadrive` installs MetaDrive there (make test does)")
    done = subprocess.run(
        [str(METADRIVE_PYTHON), str(ROOT / "tests" / "services" / "sd_check.py"), str(exported)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    checked = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert len(checked) == EDITED and all(row["tracks"] >= 2 for row in checked)


def test_the_town_is_the_one_the_cars_are_on(run: Path) -> None:
    requests = [request for request, _ in export.edited_encounters(run / "edits.jsonl")]
    assert export.infer_map(requests) == "town-a"
    with pytest.raises(ValueError, match="--map"):
        export.infer_map(
            [requests[0].model_copy(update={"ego": requests[0].ego.model_copy(update={"x": 1e5})})]
        )


def test_bad_input_is_refused_naming_it(run: Path, tmp_path: Path, capsys) -> None:
    assert export.main(["--run", str(run), "--format", "gltf"]) == 2
    assert "allowed formats are sd, xosc" in capsys.readouterr().err
    only_fallbacks = tmp_path / "edits.jsonl"
    only_fallbacks.write_text(json.dumps(_log(run)[-1]) + "\n")
    assert export.main(["--log", str(only_fallbacks)]) == 2
    assert "no edited encounter" in capsys.readouterr().err
    garbage = tmp_path / "garbage.jsonl"
    garbage.write_text("{}\n")
    assert export.main(["--log", str(garbage)]) == 2
    assert "garbage.jsonl:1: not an edit log line" in capsys.readouterr().err


def test_xosc_export_is_valid_openscenario_and_follows_t_final(run: Path, tmp_path: Path) -> None:
    scenariogeneration = pytest.importorskip(
        "scenariogeneration", reason="FORMAT=xosc needs the xosc extra (make setup installs it)"
    )
    import xmlschema

    out = tmp_path / "xosc"
    assert export.main(["--run", str(run), "--format", "xosc", "--out", str(out)]) == 0
    files = sorted(out.glob("*.xosc"))
    assert len(files) == EDITED
    # The ASAM OpenSCENARIO 1.2 schema scenariogeneration ships (its own validate_schema reads it).
    xsd = Path(scenariogeneration.__file__).parent.parent / "schemas" / "OpenSCENARIO_1_2.xsd"
    schema = xmlschema.XMLSchema(str(xsd))
    for path in files:
        assert not list(schema.iter_errors(str(path))), path
    broken = files[0].read_bytes().replace(b' revMajor="1"', b"", 1)  # a required attribute gone
    assert list(schema.iter_errors(ElementTree.ElementTree(ElementTree.fromstring(broken))))  # it can fail
    record = _log(run)[0]
    request = EditRequest.model_validate(record["request"])
    response = EditResponse.model_validate(record["response"])
    root = ElementTree.parse(out / f"{export.scenario_name(request)}.xosc").getroot()
    properties = {p.get("name"): p.get("value") for p in root.iter("Property")}
    assert properties["maneuver"] == request.maneuver and properties["source"] == run.name
    groups = {g.get("name"): g for g in root.iter("ManeuverGroup")}
    assert "ego-group" not in groups  # the ego is the system under test: placed, not driven
    vertices = list(groups["risky-group"].iter("Vertex"))
    assert len(vertices) == len(response.t_final)
    xy = np.array([[float(v.find("Position/WorldPosition").get(k)) for k in "xy"] for v in vertices])
    final = np.stack([response.t_final.x, response.t_final.y], axis=1).astype(np.float32)
    np.testing.assert_array_equal(xy.astype(np.float32), final)
    times = [float(v.get("time")) for v in vertices]
    np.testing.assert_allclose(times, np.arange(len(vertices)) / request.fps, atol=1e-6)
