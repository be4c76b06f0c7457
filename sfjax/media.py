"""Pictures and videos of test episodes: rollout videos and top-down trajectory plots.

    frames = media.video_frames(layout, trace_pose, frames, steps)   # uint8 [T, h, w, 3]
    media.write_video("rollout.mp4", frames)                         # or .gif
    media.plot_trajectories("trajectories.png", layout, pose, steps, success)

A video frame is the robot's first-person camera image (the newest frame of the observation,
upscaled by an integer factor, nearest neighbour) beside a top-down view of the maze with the
robot's pose, its trail so far and the goal. The top-down view is a numpy raster: the maze is drawn
once (``sfjax.mazes.viewer.top_down`` on a matplotlib canvas), the trail and the robot are painted
onto a copy per frame, so a 500-step episode costs well under a second to draw. The trajectory
plot draws many episodes over the maze (``viewer.top_down``): successes and failures in two
colours, every start pose a triangle along its heading, the goal a star.

Coordinates are the world frame of docs/DESIGN.md (x = col + 0.5 at cell centres, y = H - row -
0.5, north up), as the env's ``info['pose']`` (x, y, yaw) gives them.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

FRAME_HEIGHT = 256  # px of a video frame (both halves)
GAP = 8  # px between the camera image and the map
TRAIL_COLOR = (30, 100, 230)
ROBOT_COLOR = (10, 10, 10)  # black, outlined white: every colour is some cube's
ROBOT_EDGE = (255, 255, 255)
SUCCESS_COLOR = "tab:blue"
FAILURE_COLOR = "tab:red"
PLOT_DPI = 100
FPS = 8
VIDEO_FORMATS = ("mp4", "gif", "none")


def _agg():
    import matplotlib

    matplotlib.use("Agg", force=False)


def save_png(fig, path: str, dpi: int) -> str:
    """Write a matplotlib figure as a PNG of at most 256 colours, atomically. Line plots have few
    colours, so the palette keeps them exact to the eye; a committed figure is about a third of the
    size of the RGBA one savefig writes."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        pal = im.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)), f".tmp-{os.path.basename(path)}")
    pal.save(tmp, format="PNG", optimize=True)
    os.replace(tmp, path)
    return path


def _round16(n: int) -> int:
    return -(-n // 16) * 16


def map_raster(layout, px_per_cell: int) -> np.ndarray:
    """uint8 [H * px, W * px, 3]: the maze from above (``viewer.top_down``, no title, no axes)."""
    _agg()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from sfjax.mazes import viewer

    H, W = layout.shape
    fig = Figure(figsize=(W * px_per_cell / 100, H * px_per_cell / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes([0, 0, 1, 1])
    viewer.top_down(layout, ax, title="")
    ax.set_axis_off()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3]
    return np.ascontiguousarray(img[: H * px_per_cell, : W * px_per_cell])


class TopDown:
    """Paints poses and trails onto the maze raster (``map_raster``), ``px`` pixels per cell."""

    def __init__(self, layout, px: int):
        self.layout, self.px = layout, px
        self.base = map_raster(layout, px)
        H, W = layout.shape
        rows, cols = np.mgrid[0 : H * px, 0 : W * px]
        self.x = (cols + 0.5) / px  # world coordinates of the pixel centres
        self.y = H - (rows + 0.5) / px

    def segment_mask(self, p0, p1, width: float) -> np.ndarray:
        """bool [h, w]: pixels within width / 2 m of the segment p0 -> p1 (world x, y)."""
        (x0, y0), (x1, y1) = p0, p1
        dx, dy = x1 - x0, y1 - y0
        n = dx * dx + dy * dy
        t = 0.0 if n == 0 else np.clip(((self.x - x0) * dx + (self.y - y0) * dy) / n, 0.0, 1.0)
        return (self.x - x0 - t * dx) ** 2 + (self.y - y0 - t * dy) ** 2 <= (width / 2) ** 2

    def robot_mask(self, pose, radius: float = 0.28) -> np.ndarray:
        """bool [h, w]: a triangle at (x, y) pointing along yaw."""
        x, y, yaw = (float(v) for v in pose)
        c, s = np.cos(yaw), np.sin(yaw)
        pts = [(x + radius * c, y + radius * s)]
        for a in (2.5, -2.5):
            pts.append((x + radius * np.cos(yaw + a), y + radius * np.sin(yaw + a)))
        (ax_, ay), (bx, by), (cx, cy) = pts
        d = lambda px, py, qx, qy: (self.x - qx) * (py - qy) - (px - qx) * (self.y - qy)
        d1, d2, d3 = d(ax_, ay, bx, by), d(bx, by, cx, cy), d(cx, cy, ax_, ay)
        neg = (d1 < 0) | (d2 < 0) | (d3 < 0)
        pos = (d1 > 0) | (d2 > 0) | (d3 > 0)
        return ~(neg & pos)

    def frames(self, pose: np.ndarray):
        """The top-down frames of one episode's poses [T + 1, 3]: uint8 [h, w, 3] per pose."""
        trail = np.zeros(self.base.shape[:2], bool)
        for t in range(len(pose)):
            if t:
                trail |= self.segment_mask(pose[t - 1, :2], pose[t, :2], 0.08)
            img = self.base.copy()
            img[trail] = TRAIL_COLOR
            img[self.robot_mask(pose[t], 0.36)] = ROBOT_EDGE
            img[self.robot_mask(pose[t])] = ROBOT_COLOR
            yield img


def camera_image(obs: np.ndarray, channels: int, depth_max: float | None = None) -> np.ndarray:
    """uint8 [S, S, 3]: the newest frame of an observation [S, S, channels * stack] (gray / RGB
    uint8; depth float metres shown near-bright over [0, depth_max])."""
    f = np.asarray(obs)[..., -channels:]
    if f.dtype != np.uint8:
        top = depth_max or float(np.max(f)) or 1.0
        f = (255 * (1 - np.clip(f / top, 0, 1))).astype(np.uint8)
    return np.repeat(f, 3, axis=-1) if channels == 1 else f


def video_frames(layout, pose: np.ndarray, obs: np.ndarray, steps: int, channels: int) -> np.ndarray:
    """uint8 [steps + 1, h, w, 3]: one episode's frames (camera | map) from its poses [T + 1, 3]
    and observations [T + 1, S, S, C] (``rollout.Trace``), cut to its ``steps`` steps. h is
    FRAME_HEIGHT and w a multiple of 16 (what H.264 encoders take without rescaling)."""
    pose, obs = np.asarray(pose)[: steps + 1], np.asarray(obs)[: steps + 1]
    S = obs.shape[1]
    scale = max(1, FRAME_HEIGHT // S)
    H, W = layout.shape
    px = max(4, FRAME_HEIGHT // H)
    top = TopDown(layout, px)
    depth_max = float(np.max(obs[..., -channels:])) if obs.dtype != np.uint8 else None
    cam_w, map_w = S * scale, W * px
    h = max(FRAME_HEIGHT, S * scale, H * px)
    w = _round16(cam_w + GAP + map_w)
    out = np.full((len(pose), _round16(h), w, 3), 255, np.uint8)
    for t, img in enumerate(top.frames(pose)):
        cam = camera_image(obs[t], channels, depth_max)
        cam = np.repeat(np.repeat(cam, scale, 0), scale, 1)
        out[t, : cam.shape[0], :cam_w] = cam
        out[t, : img.shape[0], cam_w + GAP : cam_w + GAP + map_w] = img
    return out


def write_video(path: str, frames: np.ndarray, fps: int = FPS) -> str:
    """``frames`` (uint8 [N, h, w, 3]) as an mp4 (H.264, imageio's bundled ffmpeg) or a GIF
    (looping), by ``path``'s suffix. Written under a temporary name and renamed into place."""
    import imageio.v2 as iio

    fmt = os.path.splitext(path)[1].lower().lstrip(".")
    if fmt not in ("mp4", "gif"):
        raise ValueError(f"{path}: a video is .mp4 or .gif")
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)), f".tmp-{os.path.basename(path)}")
    if fmt == "mp4":
        with warnings.catch_warnings():  # JAX warns of any fork; the ffmpeg child execs at once
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            with iio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=16) as w:
                for f in frames:
                    w.append_data(f)
    else:
        import imageio.v3 as iio3

        iio3.imwrite(tmp, np.asarray(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path


def gif_bytes(frames: np.ndarray, fps: int = FPS) -> bytes:
    """``frames`` as the bytes of a looping GIF (what TensorBoard's image plugin animates)."""
    import imageio.v3 as iio3

    return iio3.imwrite("<bytes>", np.asarray(frames), extension=".gif", duration=int(1000 / fps), loop=0)


def plot_size(layout) -> tuple[int, int]:
    """(height, width) in pixels of ``plot_trajectories``' PNG of ``layout``."""
    w, h = _plot_inches(layout)
    return round(h * PLOT_DPI), round(w * PLOT_DPI)


def _plot_inches(layout) -> tuple[float, float]:
    H, W = layout.shape
    return 0.5 * W + 2.5, 0.5 * H + 1.0


def plot_trajectories(path: str, layout, pose: np.ndarray, steps, success, title: str | None = None) -> str:
    """A PNG of many episodes over the maze: each one's trail (``rollout.Trace.pose`` [T + 1, N, 3]
    cut to its ``steps``), successes and failures in two colours, start poses as triangles along
    their headings, the goal a star; ``plot_size(layout)`` pixels."""
    _agg()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from sfjax.mazes import viewer

    pose, steps, success = np.asarray(pose), np.asarray(steps), np.asarray(success, bool)
    fig = Figure(figsize=_plot_inches(layout), dpi=PLOT_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_axes([0.02, 0.04, 0.62, 0.88])
    n = pose.shape[1]
    title = title or f"{layout.name}: {int(success.sum())}/{n} episodes reached the goal"
    viewer.top_down(layout, ax, title=title)
    for i in np.argsort(success, kind="stable"):  # the successes on top
        xy = pose[: int(steps[i]) + 1, i, :2]
        c = SUCCESS_COLOR if success[i] else FAILURE_COLOR
        ax.plot(xy[:, 0], xy[:, 1], color=c, alpha=0.55, linewidth=1.2, zorder=5)
    for i in range(n):
        x, y, yaw = pose[0, i]
        c = SUCCESS_COLOR if success[i] else FAILURE_COLOR
        ax.plot(x, y, marker=(3, 0, np.degrees(yaw) - 90), markersize=7, color=c, markeredgecolor="k", zorder=6)
    gx, gy = layout.cell_center(*layout.goal)
    ax.plot(gx, gy, marker="*", markersize=16, color="gold", markeredgecolor="k", zorder=7)
    handles = [
        Line2D([], [], color=SUCCESS_COLOR, label=f"reached the goal ({int(success.sum())})"),
        Line2D([], [], color=FAILURE_COLOR, label=f"did not ({int((~success).sum())})"),
        Line2D([], [], color="0.5", marker=(3, 0, -90), linestyle="", markeredgecolor="k", label="start pose"),
        Line2D([], [], color="gold", marker="*", linestyle="", markersize=12, markeredgecolor="k", label="goal"),
    ]
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(0.66, 0.5), fontsize=8, frameon=False)
    return save_png(fig, path, PLOT_DPI)
