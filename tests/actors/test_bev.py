import cv2
import numpy as np

from actors.bev import BEV_CHANNELS, COLOR_EGO, COLOR_RISKY, vlm_view_png
from actors.render import main as render_main
from tests.conftest import make_env, straight_episode


def test_bev_observation_is_ego_centric():
    spec = straight_episode(min_length=60.0)
    env = make_env(map="town-a", obs="bev", vehicles_count=0)
    obs, _ = env.reset(seed=0, options={"episode": spec})
    world = env.unwrapped
    bev = obs["bev"]
    assert bev.shape == (len(BEV_CHANNELS), 120, 80) and bev.dtype == np.uint8
    assert set(np.unique(bev)) <= {0, 255}
    row, col = world.config["bev_ego_row"], 40
    assert bev[0, row, col] == 255  # drivable under the ego
    assert bev[2, row - 10 : row, col].all()  # the route runs straight ahead (up)
    assert not bev[3].any()
    world.add_parked_car(tuple(spec.start), spec.start_s + 10.0)  # 10 m ahead = 20 px up
    bev = world.bev()
    rows, cols = np.nonzero(bev[3])
    assert abs(rows.mean() - (row - 20)) < 1.5 and abs(cols.mean() - col) < 1.5
    world.risky_vehicle = world.road.vehicles[-1]
    assert np.array_equal(world.bev(), bev)  # the risky car is drawn as any car


def test_policy_bev_has_no_risky_channel():
    """The policy is not told which car is the adversary: no channel, no other pixel value."""
    assert "risky" not in BEV_CHANNELS and len(BEV_CHANNELS) == 4
    spec = straight_episode(min_length=60.0)
    env = make_env(map="town-a", obs="bev", vehicles_count=0)
    obs, _ = env.reset(seed=0, options={"episode": spec})
    assert env.observation_space["bev"].shape == (4, 120, 80) and obs["bev"].shape == (4, 120, 80)
    world = env.unwrapped
    world.add_parked_car(tuple(spec.start), spec.start_s + 10.0)
    before = world.bev()
    world.risky_vehicle = world.road.vehicles[-1]
    after = world.bev()
    assert before[3].any() and np.array_equal(before, after)


def test_vlm_view_png_uses_paper_colours():
    env = make_env(map="town-a")
    env.reset(seed=0)
    world = env.unwrapped
    world.risky_vehicle = world.others()[0]
    world.vehicle.position = world.risky_vehicle.position + np.array([8.0, 0.0])
    ego, others, risky = world.boxes()
    png = vlm_view_png(world.raster, ego, others, risky, world.route.points)
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (160, 160, 3)
    assert tuple(image[80, 80]) == COLOR_EGO
    assert (image == COLOR_RISKY).all(axis=-1).sum() > 10


def test_render_cli_writes_picture_and_video(tmp_path):
    out, video = tmp_path / "map.png", tmp_path / "drive.mp4"
    assert render_main(["--map", "town-b", "--seed", "1", "--out", str(out)]) == 0
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape[0] > 200
    assert render_main(["--map", "town-b", "--seed", "1", "--video", str(video), "--steps", "12"]) == 0
    capture = cv2.VideoCapture(str(video))
    frames = 0
    while capture.read()[0]:
        frames += 1
    assert frames >= 10


def test_every_risky_agent_has_a_colour_of_its_own_in_the_vlm_picture() -> None:
    """An agent's colour is the only thing in the picture drawn in it (the prompt names agents by it)."""
    import actors.bev as bev
    from proto.palette import AGENT_COLOURS

    scene = {
        name: getattr(bev, name)
        for name in (
            "COLOR_BACKGROUND",
            "COLOR_DRIVABLE",
            "COLOR_MARKING",
            "COLOR_EGO",
            "COLOR_OTHER",
            "COLOR_ROUTE",
        )
    }
    agents = [colour.bgr for colour in AGENT_COLOURS.values()]
    assert len(set(agents)) == len(agents)
    for agent_id, colour in AGENT_COLOURS.items():
        assert colour.bgr not in scene.values(), (agent_id, colour.name, scene)
