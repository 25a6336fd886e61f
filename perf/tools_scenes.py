"""Render one picture of every FLEET-TOOLS task scene into ``docs/results/tools/`` (regenerable).

    python perf/tools_scenes.py --out docs/results/tools

For each task the keypoint expert runs from ``reset(seed=--seed)`` with tool instance ``--tool``
until ``--phase`` of its planned trajectory (the tool at work on the object); the plant state is
then copied into a copy of the scene with one colour camera (Drake ``RenderEngineVtk``, EGL,
headless) and the image is written as ``scene-<task>.png``. The scenes are those of the env
(``fleetmerge.envs.tools.scene.build_scene``); only the camera is added. ``scenes.md`` lists the
pictures, with paths relative to the folder above ``--out``, for
``fleetmerge results ... --append docs/results/tools/scenes.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from fleetmerge.envs.tools import TASKS, ExpertPolicy, ToolsEnv
from fleetmerge.envs.tools.env import CONTROL_DT
from fleetmerge.envs.tools.scene import CameraConfig, SceneConfig, build_scene

CAMERA = CameraConfig(eye=(0.95, 0.6, 0.5), target=(0.5, 0.0, 0.15), width=480, height=360, fov_y=np.pi / 4.5)


def render_task(task: str, tool: int, seed: int, phase: float) -> np.ndarray:
    """The RGB image ``(H, W, 3)`` uint8 of ``task`` at ``phase`` of the expert's trajectory."""
    env = ToolsEnv(task, tool, num_points=64)
    env.reset(seed=seed)
    expert = ExpertPolicy(env)
    expert.reset(seed)
    assert expert.trajectory is not None
    for _ in range(int(phase * expert.trajectory.end_time() / CONTROL_DT)):
        env.step(expert(None))
    scene = build_scene(SceneConfig(task, tool, env.scene.plant.time_step(), (CAMERA,)))
    context = scene.diagram.CreateDefaultContext()
    scene.plant.GetMyMutableContextFromRoot(context).SetStateAndParametersFrom(env.plant_context)
    camera = scene.cameras[0]
    rgba = camera.color_image_output_port().Eval(camera.GetMyContextFromRoot(context)).data
    return np.asarray(rgba)[..., :3].astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/results/tools"))
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--tool", type=int, default=1, help="tool instance (0-4)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--phase", type=float, default=0.6, help="fraction of the expert's trajectory")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    lines = [
        "## Task scenes",
        "",
        f"Rendered by `python perf/tools_scenes.py --out {args.out}` (Drake `RenderEngineVtk`, "
        f"headless): tool instance {args.tool}, reset seed {args.seed}, the expert at {args.phase:.0%} "
        "of its trajectory.",
        "",
    ]
    for task in args.tasks:
        path = args.out / f"scene-{task}.png"
        Image.fromarray(render_task(task, args.tool, args.seed, args.phase)).save(path, optimize=True)
        print(f"{path}  {path.stat().st_size / 1024:.0f} KB")
        lines += [f"![{task}]({args.out.name}/{path.name})", ""]
    (args.out / "scenes.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
