"""Steps/s of the pixel tasks against dm_control's default rendering, at the same image size.

    python bench/render.py [--steps 300] [--rounds 3] [--envs visual-reacher-easy,...]

For each task, in one run and alternating rounds (the best round of each counts, so background
load hurts all alike), with the same pre-drawn uniform random actions:

- ``dm_control``: the suite env's `step` followed by `physics.render(H, W, camera_id=0)`, the
  way pixel RL code commonly renders dm_control (shadows, reflections, skybox, dm_control's
  render context, 28 x 16 facets per primitive).
- ``mintime``: `mintime.make(ENV, formulation="min-time")` stepping, its observations included
  (the frame stack and proprio): the env's own reused renderer (mintime.envs.visual).
- ``mintime, no MSAA``: the same with multisampling off, to show what antialiasing costs.
- ``numpy raster`` (reacher only): the state env's step plus a direct NumPy rasteriser of the
  reacher's few planar geoms (flat-shaded discs and capsules, top-down), a prototype to measure
  what skipping OpenGL would buy; its fidelity to MuJoCo's image is printed too.

The required ratio mintime / dm_control is >= 5.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore")
# A script owns its process: headless MuJoCo rendering (EGL) unless MUJOCO_GL says otherwise,
# set before anything imports mujoco (the library leaves it to its caller).
os.environ.setdefault("MUJOCO_GL", "egl")

import mintime  # noqa: E402
from mintime.envs.visual import SceneRenderer, latest_frame  # noqa: E402

DM_CONTROL = {
    "visual-reacher-easy": ("reacher", "easy"),
    "visual-reacher-hard": ("reacher", "hard"),
    "visual-ball-in-cup": ("ball_in_cup", "catch"),
}


def time_dm_control(domain: str, task: str, size: tuple[int, int],
                    actions: np.ndarray) -> float:
    from dm_control import suite

    env = suite.load(domain, task, task_kwargs={"random": 0})
    env.reset()
    height, width = size
    env.physics.render(height, width, camera_id=0)  # the context is made once, not timed
    start = time.perf_counter()
    for a in actions:
        if env.step(a).last():
            env.reset()
        env.physics.render(height, width, camera_id=0)
    rate = len(actions) / (time.perf_counter() - start)
    env.physics.free()
    return rate


def time_mintime(env_id: str, actions: np.ndarray, multisample: bool = True) -> float:
    env = mintime.make(env_id, formulation="min-time", seed=0)
    if not multisample:
        inner = env.unwrapped
        model = inner.renderer._renderer.model
        saved = model.vis.quality.offsamples
        model.vis.quality.offsamples = 0
        camera = inner.renderer.camera
        inner.renderer.close()
        inner.renderer = SceneRenderer(model, *inner.image_size, camera)
        model.vis.quality.offsamples = saved
    env.reset()
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    rate = len(actions) / (time.perf_counter() - start)
    env.close()
    return rate


class ReacherRaster:
    """A NumPy rasteriser of the reacher seen from mintime's top-down camera: the ground as one
    colour, the target and fingertip as discs, the two links as capsules, the shoulder as a
    disc, each flat-shaded in the colour MuJoCo gives its centre, with a one-pixel linear
    edge ramp for antialiasing. Each geom is drawn only inside its bounding box."""

    def __init__(self, env: object, colours_from: np.ndarray) -> None:
        from mintime.envs.visual import REACHER_CAMERA

        self.env = env
        physics = env.task_env.physics
        self.physics = physics
        height, width = env.image_size
        self.height, self.width = height, width
        camera = REACHER_CAMERA.mjv_camera(physics.model.ptr, height, width)
        # Everything lies near the plane z = 0.01; at the camera's distance d a length there
        # scales by d / (d - 0.01) against the lookat plane z = 0.
        fit = camera.distance * np.tan(np.radians(physics.model.vis.global_.fovy) / 2)
        self.px_per_m = (height / 2) / fit * camera.distance / (camera.distance - 0.01)
        named = physics.named
        self.radius = {name: named.model.geom_size[name, 0] for name in
                       ("arm", "hand", "finger", "target", "root")}
        self.colour = {}
        for name in ("finger", "target", "root"):
            row, col = self._pixel(named.data.geom_xpos[name, :2])
            self.colour[name] = colours_from[int(row), int(col)].astype(np.float32)
        for name in ("arm", "hand"):
            row, col = self._pixel(named.data.geom_xpos[name, :2])
            self.colour[name] = colours_from[int(row), int(col)].astype(np.float32)
        self.background = colours_from[1, 1].astype(np.float32)
        self.image = np.empty((height, width, 3), dtype=np.float32)

    def _pixel(self, xy: np.ndarray) -> tuple[float, float]:
        col = self.width / 2 + xy[0] * self.px_per_m - 0.5
        row = self.height / 2 - xy[1] * self.px_per_m - 0.5
        return row, col

    def _paint(self, a: np.ndarray, b: np.ndarray, radius_m: float, colour: np.ndarray) -> None:
        """A capsule from a to b (a disc when a == b), in pixel units."""
        r = radius_m * self.px_per_m
        (ra, ca), (rb, cb) = self._pixel(a), self._pixel(b)
        r0 = max(int(min(ra, rb) - r - 1), 0)
        r1 = min(int(max(ra, rb) + r + 2), self.height)
        c0 = max(int(min(ca, cb) - r - 1), 0)
        c1 = min(int(max(ca, cb) + r + 2), self.width)
        if r0 >= r1 or c0 >= c1:
            return
        rows = np.arange(r0, r1, dtype=np.float32)[:, None]
        cols = np.arange(c0, c1, dtype=np.float32)[None, :]
        dr, dc = rb - ra, cb - ca
        length2 = dr * dr + dc * dc
        if length2 > 0:
            t = np.clip(((rows - ra) * dr + (cols - ca) * dc) / length2, 0.0, 1.0)
        else:
            t = 0.0
        dist = np.hypot(rows - (ra + t * dr), cols - (ca + t * dc))
        cover = np.clip(r + 0.5 - dist, 0.0, 1.0)[..., None]
        box = self.image[r0:r1, c0:c1]
        box += cover * (colour - box)

    def render(self) -> np.ndarray:
        data = self.physics.named.data
        self.image[:] = self.background
        shoulder = data.xpos["arm", :2]
        hand = data.xpos["hand", :2]
        finger = data.xpos["finger", :2]
        # Bottom to top: the links (z 0..0.02), the shoulder's post (0..0.02, drawn over them),
        # the fingertip, the target sphere (up to z 0.06).
        self._paint(shoulder, hand, self.radius["arm"], self.colour["arm"])
        self._paint(hand, hand + 0.1 / 0.12 * (finger - hand), self.radius["hand"],
                    self.colour["hand"])
        self._paint(shoulder, shoulder, self.radius["root"], self.colour["root"])
        self._paint(finger, finger, self.radius["finger"], self.colour["finger"])
        target = data.geom_xpos["target", :2]
        self._paint(target, target, self.radius["target"], self.colour["target"])
        return self.image.astype(np.uint8)


def time_raster(env_id: str, actions: np.ndarray) -> tuple[float, float, float]:
    """(steps/s of state step + raster, frames/s of the raster alone, mean |raster - MuJoCo|
    per channel in 0..255 over the run)."""
    env = mintime.make(env_id, formulation="min-time", seed=0)
    obs, _ = env.reset()
    inner = env.unwrapped
    raster = ReacherRaster(inner, latest_frame(obs["pixels"]))
    task = inner.task_env
    task.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        task.step(a)
        raster.render()
    steps = len(actions) / (time.perf_counter() - start)
    start = time.perf_counter()
    for _ in range(len(actions)):
        raster.render()
    frames = len(actions) / (time.perf_counter() - start)
    errors = []
    env.reset(seed=1)
    for a in actions[:100]:
        obs, *_ = env.step(a)
        errors.append(np.abs(raster.render().astype(int)
                             - latest_frame(obs["pixels"]).astype(int)).mean())
    env.close()
    return steps, frames, float(np.mean(errors))


def time_render_only(env_id: str, n: int) -> float:
    env = mintime.make(env_id, seed=0).unwrapped
    env.reset()
    data = env._data()
    start = time.perf_counter()
    for _ in range(n):
        env.renderer.render(data)
    rate = n / (time.perf_counter() - start)
    env.close()
    return rate


def ablation(env_id: str, n: int, rounds: int) -> None:
    """Render-only frames/s of mintime's renderer with one of its choices undone at a time."""
    import mujoco

    env = mintime.make(env_id, seed=0).unwrapped
    env.reset()
    model, data = env.renderer._renderer.model, env._data()
    height, width = env.image_size
    camera = env.renderer.camera

    def make(offsize=None, slices=12, stacks=6, samples=None, flags_on=False):
        visual, quality = model.vis.global_, model.vis.quality
        saved = (visual.offwidth, visual.offheight, quality.offsamples)
        if samples is not None:
            quality.offsamples = samples
        renderer = SceneRenderer(model, height, width, camera, slices, stacks)
        if offsize is not None:  # a second renderer whose framebuffer is the model's default
            renderer.close()
            quality.numslices, quality.numstacks = slices, stacks
            visual.offwidth, visual.offheight = offsize
            renderer._renderer = mujoco.Renderer(model, height, width)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG,
                         mujoco.mjtRndFlag.mjRND_HAZE):
                renderer._renderer.scene.flags[flag] = 0
            quality.numslices, quality.numstacks = 28, 16
        visual.offwidth, visual.offheight, quality.offsamples = saved
        if flags_on:
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                renderer._renderer.scene.flags[flag] = 1
        return renderer

    variants = {
        "mintime's renderer": {},
        "framebuffer 640x480": {"offsize": (640, 480)},
        "primitives 28x16": {"slices": 28, "stacks": 16},
        "no multisampling": {"samples": 0},
        "shadows+reflection+skybox on": {"flags_on": True},
    }
    renderers = {name: make(**kw) for name, kw in variants.items()}
    best = dict.fromkeys(variants, 0.0)
    for _ in range(rounds):
        for name, renderer in renderers.items():
            renderer.render(data)
            start = time.perf_counter()
            for _ in range(n):
                renderer.render(data)
            best[name] = max(best[name], n / (time.perf_counter() - start))
    print(f"\nrender-only frames/s, {env_id} {height}x{width}, one choice undone at a time:")
    for name, fps in best.items():
        print(f"  {name:<30} {fps:>8,.0f}")
    env.close()


def main() -> None:
    import mujoco

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--envs", default="visual-reacher-easy,visual-ball-in-cup,"
                                          "sim-visual-reacher")
    parser.add_argument("--ablation", action="store_true",
                        help="also: what each rendering choice buys (render-only frames/s)")
    args = parser.parse_args()

    print(f"{'task':<20} {'image HxW':>9} {'dm_control':>11} {'mintime':>9} {'no MSAA':>9} "
          f"{'ratio':>6} {'render only':>12} {'numpy raster':>13}")
    for env_id in args.envs.split(","):
        spec = mintime.ENVS[env_id]
        size = tuple(spec.options["image_size"])
        dim = mintime.make(env_id).action_space.shape[0]
        actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, dim))
        best: dict[str, float] = {}
        for _ in range(args.rounds):
            if env_id in DM_CONTROL:
                rate = time_dm_control(*DM_CONTROL[env_id], size, actions)
                best["dm"] = max(best.get("dm", 0.0), rate)
            best["ours"] = max(best.get("ours", 0.0), time_mintime(env_id, actions))
            best["no_msaa"] = max(best.get("no_msaa", 0.0),
                                  time_mintime(env_id, actions, multisample=False))
        render_only = time_render_only(env_id, args.steps)
        raster = ""
        if "reacher" in env_id and env_id in DM_CONTROL:
            steps, frames, error = time_raster(env_id, actions)
            raster = f"{steps:,.0f} ({frames:,.0f} fps, |err| {error:.1f})"
        dm = best.get("dm")
        ratio = f"{best['ours'] / dm:>5.1f}x" if dm else "    -"
        dm_text = f"{dm:>11,.0f}" if dm else f"{'-':>11}"
        print(f"{env_id:<20} {size[0]:>4}x{size[1]:<4} {dm_text} {best['ours']:>9,.0f} "
              f"{best['no_msaa']:>9,.0f} {ratio:>6} {render_only:>9,.0f} fps {raster:>13}")
    print("steps/s (env step + its image); ratio = mintime / dm_control (required >= 5); "
          "render only: mintime's renderer alone; numpy raster: state step + a NumPy "
          "rasteriser prototype (frames/s alone, mean |difference| from MuJoCo's image in "
          "0..255)")
    print(f"MuJoCo {mujoco.__version__}, MUJOCO_GL=egl; timings: best of {args.rounds} rounds "
          f"of {args.steps} steps")
    if args.ablation:
        for env_id in args.envs.split(","):
            ablation(env_id, args.steps, args.rounds)


if __name__ == "__main__":
    main()
