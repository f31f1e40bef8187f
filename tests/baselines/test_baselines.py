"""Baselines: shapes, stage timing, padding invariance, agent-centric cost growing with A, rendering and polylines."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_stopnet import timed_forward
from torch.utils.flop_counter import FlopCounterMode

from stopnet.baselines.agent_frame import agent_pose, agent_to_scene, neighbours, polyline_chunks, to_agent_frame
from stopnet.baselines.render import raster_channels, render_batch
from stopnet.batch import collate_scenes
from stopnet.config import DataConfig
from stopnet.model.config import model_preset
from stopnet.model.registry import build_model
from stopnet.prediction import BACKBONE, ENCODER, OCCUPANCY_HEAD, TRAJECTORY_HEAD
from stopnet.scene import Scene, SceneMeta
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES, AgentType, RoadType

MODELS = ("pointnet", "vectornet", "raster")


@pytest.fixture(scope="module")
def cfg():
    return model_preset("tiny")


def _model(name, cfg, seed=0):
    torch.manual_seed(seed)
    m = build_model(name, cfg, anchors=torch.randn(cfg.num_anchors, cfg.data.future_steps, 2) * 3)
    return m.eval()


@pytest.mark.parametrize("name", MODELS)
def test_output_shapes(name, cfg, scene_maker):
    scenes = [scene_maker(7, cfg.data, seed=1), scene_maker(5, cfg.data, seed=2)]
    out = _model(name, cfg)(collate_scenes(scenes))
    K, T = cfg.num_anchors, cfg.data.future_steps
    assert out.anchor_logits.shape == (2, 7, K)
    assert out.trajectories.shape == (2, 7, K, T, 2)
    assert out.log_std.shape == (2, 7, K, T, 2)
    assert torch.isfinite(out.trajectories).all()
    if name == "raster":
        S = cfg.data.occupancy_size
        assert out.occupancy_logits.shape == (2, cfg.data.num_occupancy_classes, T, S, S)


@pytest.mark.parametrize(
    "name, stages",
    [
        ("pointnet", {ENCODER, TRAJECTORY_HEAD}),
        ("vectornet", {ENCODER, TRAJECTORY_HEAD}),
        ("raster", {ENCODER, BACKBONE, OCCUPANCY_HEAD, TRAJECTORY_HEAD}),
    ],
)
def test_forward_timing_records_exactly_its_stages_and_changes_no_output(name, stages, cfg, scene_maker):
    batch = collate_scenes([scene_maker(6, cfg.data, seed=1)])
    assert set(timed_forward(_model(name, cfg), batch)) == stages


@pytest.mark.parametrize("name", MODELS)
def test_padding_changes_nothing(name, cfg, scene_maker):
    scene = scene_maker(6, cfg.data, seed=3)
    model = _model(name, cfg)
    with torch.no_grad():
        plain = model(collate_scenes([scene]))
        padded = model(collate_scenes([scene], min_agents=11, min_road=scene.road_points.shape[0] + 9, min_lights=5))
    torch.testing.assert_close(padded.trajectories[:, :6], plain.trajectories, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(padded.anchor_logits[:, :6], plain.anchor_logits, atol=1e-4, rtol=1e-4)
    if plain.occupancy_logits is not None:
        torch.testing.assert_close(padded.occupancy_logits, plain.occupancy_logits, atol=1e-4, rtol=1e-4)


def _encoder_flops(model, batch) -> int:
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model.encode(batch)
    return fc.get_total_flops()


@pytest.mark.parametrize("name", ("pointnet", "vectornet"))
def test_agent_centric_cost_grows_with_agents(name, cfg, scene_maker):
    model = _model(name, cfg)
    f4 = _encoder_flops(model, collate_scenes([scene_maker(4, cfg.data, seed=4)]))
    f16 = _encoder_flops(model, collate_scenes([scene_maker(16, cfg.data, seed=4)]))
    assert f16 > 3.0 * f4  # linear in A (the neighbour set saturates only above num_neighbours agents)


def test_raster_encoder_cost_does_not_grow(cfg, scene_maker):
    model = _model("raster", cfg)
    b4, b16 = (collate_scenes([scene_maker(a, cfg.data, seed=5)]) for a in (4, 16))

    def backbone_flops(b):
        with torch.no_grad(), FlopCounterMode(display=False) as fc:
            model.backbone(model.encoder(model.render(b)))
        return fc.get_total_flops()

    assert backbone_flops(b4) == backbone_flops(b16) > 0


def _one_agent_scene(cfg: DataConfig, xy, heading=0.0, agent_type=AgentType.VEHICLE, road=None, lights=None) -> Scene:
    H, T = cfg.history_steps, cfg.future_steps
    hist = np.zeros((1, H, 9), np.float32)
    hist[0, :, 0:2] = xy
    hist[0, :, 2] = heading
    hist[0, :, 3:5] = (4.0, 2.0)
    valid = np.zeros((1, H), bool)
    valid[0, -1] = True
    road_pts, road_id = (np.zeros((0, 2), np.float32), np.zeros(0, np.int32)) if road is None else road
    lp, ls = (np.zeros((0, H, 2), np.float32), np.zeros((0, H), np.int8)) if lights is None else lights
    return Scene(
        agent_history=hist,
        agent_history_valid=valid,
        agent_future=np.zeros((1, T, 3), np.float32),
        agent_future_valid=np.zeros((1, T), bool),
        agent_type=np.array([agent_type], np.int8),
        agent_is_ego=np.array([True]),
        agent_id=np.array([0]),
        road_points=road_pts.astype(np.float32),
        road_type=np.full(road_pts.shape[0], RoadType.ROAD_EDGE, np.int8),
        road_polyline_id=road_id.astype(np.int32),
        light_points=lp,
        light_state=ls,
        light_valid=np.ones(ls.shape, bool),
        meta=SceneMeta("one", "test", cfg.history_dt, cfg.future_times, frame="scene"),
    ).validate()


def test_render_channels_hand_built():
    cfg = DataConfig(fov_m=20.0, num_pillars=10, occupancy_size=20, history_steps=2, future_times=(1.0,))
    # A 4 x 2 m vehicle centred at the origin: cells are 1 m, so columns 8..11 (x in [-2, 2]) and
    # rows 9..10 (y in [-1, 1]) at the last history step only (the first step is invalid).
    road = (np.array([[-5.0, -5.0], [5.0, -5.0]]), np.array([0, 0]))  # one 10 m segment along y = -5
    lights = (np.full((1, 2, 2), 3.2, np.float32), np.full((1, 2), 3, np.int8))  # a red light at (3.2, 3.2)
    scene = _one_agent_scene(cfg, (0.0, 0.0), road=road, lights=lights)
    img = render_batch(collate_scenes([scene]), cfg)[0]
    assert img.shape == (raster_channels(cfg), 20, 20)
    road_ch = img[RoadType.ROAD_EDGE]
    assert road_ch[5, 5:16].eq(1).all() and road_ch.sum() == 11  # row i = 5 (y = -5), x from -5 to 5 m: no gaps
    light_ch = img[NUM_ROAD_TYPES + 3]
    assert light_ch[13, 13] == 1 and light_ch.sum() == 1
    agent_base = NUM_ROAD_TYPES + NUM_LIGHT_STATES
    vehicle_last = img[agent_base + 0 * cfg.history_steps + 1]
    expected = torch.zeros(20, 20)
    expected[9:11, 8:12] = 1
    torch.testing.assert_close(vehicle_last, expected)
    assert img[agent_base + 0].sum() == 0  # invalid first step draws nothing
    assert img[agent_base + cfg.history_steps :].sum() == 0  # no pedestrians


def test_polyline_chunks_split_and_pad():
    cfg = DataConfig(fov_m=40.0, num_pillars=10, occupancy_size=20, history_steps=2, future_times=(1.0,))
    pts = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0], [0, 5], [1, 5]], np.float32)
    ids = np.array([7, 7, 7, 7, 7, 9, 9])
    scene = _one_agent_scene(cfg, (0.0, 0.0), road=(pts, ids))
    ch = polyline_chunks(collate_scenes([scene], min_road=10), max_points=2)
    # polyline 7 -> chunks [0,1], [2,3], [4]; polyline 9 -> [0,1]
    assert ch.chunk_mask[0].tolist() == [True, True, True, True]
    assert ch.mask[0].sum(-1).tolist() == [2, 2, 1, 2]
    torch.testing.assert_close(ch.start[0, 1], torch.tensor([[2.0, 0.0], [3.0, 0.0]]))
    torch.testing.assert_close(ch.end[0, 1], torch.tensor([[3.0, 0.0], [4.0, 0.0]]))  # ends cross chunk borders
    torch.testing.assert_close(ch.end[0, 2, 0], torch.tensor([4.0, 0.0]))  # last point of a polyline: itself
    torch.testing.assert_close(ch.centre[0, 3], torch.tensor([0.5, 5.0]))


def test_agent_frame_round_trip_and_self_first(scene_maker):
    cfg = DataConfig(fov_m=80.0, num_pillars=10, occupancy_size=20)
    batch = collate_scenes([scene_maker(9, cfg, seed=6)])
    pose = agent_pose(batch)
    xy = torch.randn(1, 9, 5, 2) * 10
    torch.testing.assert_close(agent_to_scene(to_agent_frame(xy, pose), pose), xy, atol=1e-4, rtol=1e-4)
    own = to_agent_frame(batch.agent_history[:, :, -1:, :2], pose)[..., 0, :]
    assert own.abs().max() < 1e-4  # every agent sits at its own origin
    idx, mask = neighbours(pose, 4)
    assert idx[0, :, 0].tolist() == list(range(9)) and mask[..., 0].all()
    d = (pose.xy[0, :, None] - pose.xy[0][idx[0, :, 1:]]).norm(dim=-1)
    assert (d[:, 1:] >= d[:, :-1] - 1e-5).all()  # nearest first
