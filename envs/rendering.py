"""Top-down rgb_array frames on highway-env's ``WorldSurface``, lane markings and ego graphics.

Drawn back to front: blocks, asphalt, sidewalks, zebra crosswalks, highway-env lane markings
(or, for log replay, the log's road polylines), the ego route, the predicted-occupancy overlay,
traffic lights at the stop lines, background agents (vehicles blue, cyclists green, pedestrians
orange) and the ego (highway-env's ``VehicleGraphics``). The world is drawn with +y down, as
highway-env does, and the frame is flipped at the end so +y points up like in every plot.

Only off-screen surfaces are used (no ``pygame.display``), so it works headless; do not set
``SDL_VIDEODRIVER=dummy`` (highway-env's own viewer draws black frames then).
"""

from __future__ import annotations

import numpy as np
import pygame
from highway_env.road.graphics import LaneGraphics, WorldSurface
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from envs.urban_map import UrbanMap
from stopnet.geometry import box_corners
from stopnet.types import AgentType, LightState, RoadType

_BG = (70, 95, 70)
_ASPHALT = (95, 95, 100)
_SIDEWALK = (175, 170, 160)
_ZEBRA = (235, 235, 235)
_AGENT = {
    int(AgentType.VEHICLE): (70, 130, 230),
    int(AgentType.CYCLIST): (40, 190, 80),
    int(AgentType.UNKNOWN): (150, 150, 150),
}
_PED = (255, 140, 0)
_LIGHT = {
    int(LightState.GREEN): (0, 220, 0),
    int(LightState.YELLOW): (240, 220, 0),
    int(LightState.RED): (230, 0, 0),
    int(LightState.UNKNOWN): (128, 128, 128),
}
_ROAD = {int(RoadType.LANE_CENTER): (120, 120, 125), int(RoadType.ROAD_LINE): (230, 230, 230), int(RoadType.ROAD_EDGE): (30, 30, 30),
         int(RoadType.CROSSWALK): (240, 240, 240), int(RoadType.STOP_LINE): (255, 255, 255), int(RoadType.SIDEWALK): (175, 170, 160)}  # fmt: skip
# Agent polygons are drawn clockwise from the front-left corner (FL, FR, RR, RL): box_corners' order reversed.
_CLOCKWISE = [0, 3, 2, 1]
_OCC_TINT = [(255, 40, 40), (255, 0, 255), (0, 255, 255)]


class CrowdRenderer:
    """Renders frames of ``size`` (width, height) px showing ``fov_m`` metres across the width."""

    def __init__(self, size: tuple[int, int], fov_m: float) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.surface = WorldSurface(self.size, 0, pygame.Surface(self.size))
        self.surface.scaling = self.size[0] / fov_m
        self.surface.centering_position = [0.5, 0.5]

    def _poly(self, pts: np.ndarray, color: tuple[int, int, int], width: int = 0) -> None:
        sf = self.surface
        pix = [sf.vec2pix(p) for p in pts]
        if width == 0:
            pygame.draw.polygon(sf, color, pix)
        else:
            pygame.draw.lines(sf, color, False, pix, width)

    def render(
        self,
        centre: np.ndarray,
        umap: UrbanMap | None,
        road_points: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
        boxes: np.ndarray,
        kinds: np.ndarray,
        light_xy: np.ndarray,
        light_state: np.ndarray,
        ego: Vehicle,
        route: np.ndarray | None = None,
        overlay: np.ndarray | None = None,
        overlay_pose: tuple[np.ndarray, float, float] | None = None,
    ) -> np.ndarray:
        """uint8 [H, W, 3] frame centred on ``centre`` (world, [2]).

        Args:
            umap: the synthetic map (asphalt, sidewalks, crosswalks, highway-env lanes), or None.
            road_points: (points [R, 2], types [R], polyline ids [R]) drawn as polylines (log replay).
            boxes: [n, 5] background agents (world frame); kinds: [n] AgentType ids.
            light_xy: [L, 2]; light_state: [L] LightState ids.
            overlay: float [C, H, W] occupancy in [0, 1] on the grid centred on the ego (scene frame).
            overlay_pose: (ego xy [2], ego heading [rad], fov [m]) placing the overlay in the world.
        """
        sf = self.surface
        sf.fill(_BG)
        centre = np.asarray(centre, np.float64)
        sf.move_display_window_to(centre)
        view = 0.75 * max(self.size) / sf.scaling  # [m] beyond the half diagonal of the frame
        seen = np.abs(boxes[:, :2] - centre).max(axis=1) < view
        boxes, kinds = boxes[seen], kinds[seen]
        if umap is not None:
            self._draw_map(umap, centre, view)
        if road_points is not None:
            self._draw_polylines(*road_points)
        if route is not None and len(route) > 1:
            self._poly(route, (90, 170, 255), max(1, sf.pix(0.4)))
        if overlay is not None and overlay_pose is not None:
            self._draw_overlay(overlay, *overlay_pose)
        for xy, st in zip(light_xy, light_state):
            pygame.draw.circle(sf, _LIGHT.get(int(st), (128, 128, 128)), sf.vec2pix(xy), max(2, sf.pix(0.9)))
        ped = kinds == int(AgentType.PEDESTRIAN)
        corners = box_corners(boxes[~ped])[:, _CLOCKWISE]
        for k, c in zip(kinds[~ped], corners):
            self._poly(c, _AGENT.get(int(k), (150, 150, 150)))
            pygame.draw.polygon(sf, (20, 20, 20), [sf.vec2pix(p) for p in c], 1)
        r = max(3, sf.pix(0.35))
        for xy in boxes[ped, :2]:
            pygame.draw.circle(sf, _PED, sf.vec2pix(xy), r)
            pygame.draw.circle(sf, (60, 30, 0), sf.vec2pix(xy), r, 1)
        VehicleGraphics.display(ego, sf, offscreen=True)
        frame = np.moveaxis(pygame.surfarray.array3d(sf), 0, 1)  # [H, W, 3], +y down
        return np.ascontiguousarray(frame[::-1])

    def _draw_map(self, umap: UrbanMap, centre: np.ndarray, view: float) -> None:
        for poly in umap.asphalt:
            self._poly(poly, _ASPHALT)
        for poly in umap.sidewalks:
            self._poly(poly, _SIDEWALK)
        for cw in umap.crosswalks:
            # Zebra stripes along the crosswalk's long side (corners 0 -> 1).
            a, b, c, d = cw
            n = 10
            for k in range(0, n, 2):
                t0, t1 = k / n, (k + 1) / n
                self._poly(np.array([a + t0 * (b - a), a + t1 * (b - a), d + t1 * (c - d), d + t0 * (c - d)]), _ZEBRA)
        for line in umap.stop_lines:
            pygame.draw.line(
                self.surface,
                _ZEBRA,
                self.surface.vec2pix(line[0]),
                self.surface.vec2pix(line[1]),
                max(1, self.surface.pix(0.4)),
            )
        mid = umap.seg_xy[np.arange(len(umap.seg_len)), umap.seg_npts // 2]
        near = np.abs(mid - centre).max(axis=1) < view + umap.seg_len / 2
        for lane, kind, ok in zip(umap.seg_lanes, umap.seg_kind, near):
            if kind == 0 and ok:
                LaneGraphics.display(lane, self.surface)

    def _draw_polylines(self, pts: np.ndarray, types: np.ndarray, pids: np.ndarray) -> None:
        if len(pts) == 0:
            return
        breaks = np.flatnonzero(np.diff(pids) != 0) + 1
        for seg, t in zip(np.split(pts, breaks), types[np.r_[0, breaks]]):
            if len(seg) > 1:
                self._poly(seg, _ROAD.get(int(t), (200, 200, 200)), 2 if t != RoadType.LANE_CENTER else 1)

    def _draw_overlay(self, occ: np.ndarray, xy: np.ndarray, heading: float, fov: float) -> None:
        C, H, W = occ.shape
        rgb = np.zeros((H, W, 3), np.float32)
        alpha = np.zeros((H, W), np.float32)
        for c in range(C):
            tint = np.array(_OCC_TINT[c % len(_OCC_TINT)], np.float32)
            rgb = np.maximum(rgb, occ[c, ..., None] * tint)
            alpha = np.maximum(alpha, occ[c])
        layer = pygame.Surface((W, H), pygame.SRCALPHA)
        # surfarray is indexed [x, y]: columns j along +x, rows i along +y (the surface's y is down, as the world's).
        pygame.surfarray.pixels3d(layer)[:] = np.transpose(rgb, (1, 0, 2)).astype(np.uint8)
        pygame.surfarray.pixels_alpha(layer)[:] = (np.transpose(alpha) * 170).astype(np.uint8)
        px = max(1, self.surface.pix(fov))
        layer = pygame.transform.smoothscale(layer, (px, px))
        layer = pygame.transform.rotate(layer, -np.degrees(heading))
        cx, cy = self.surface.vec2pix(xy)
        self.surface.blit(layer, layer.get_rect(center=(cx, cy)))
