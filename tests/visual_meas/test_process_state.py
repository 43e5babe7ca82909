"""The library leaves the process alone: importing da4ad.visual_meas and constructing a
Localizer change neither the environment nor torch's thread count (the CLI or a host sets them:
da4ad.runtime.configure_process). Run in a fresh interpreter, so that nothing imported before
(this test session's conftest sets torch's threads) hides a change."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = textwrap.dedent('''
    import json, os, sys
    sys.path.insert(0, sys.argv[2])
    env0 = dict(os.environ)
    import da4ad.visual_meas
    env_package = dict(os.environ)
    import cv2  # noqa: F401  OpenCV's own loader sets LD_LIBRARY_PATH when imported: not ours
    import torch
    torch.set_num_threads(3)  # a thread count no packaged config asks for
    threads0, env0_torch = torch.get_num_threads(), dict(os.environ)
    import numpy as np
    from da4ad.visual_meas import calibrate, evaluate, localizer, mapping, network, train, visualize  # noqa: F401
    from da4ad.visual_meas.localizer import Localizer, LocalizerConfig
    from da4ad.visual_meas.mapdb import MapDB, MapKeypoints
    from vm_sim import fresh_weights
    from vm_synthetic import camera, pose, scene_points, unit_descriptors
    out = sys.argv[1]
    rng = np.random.default_rng(0)
    T = pose(10.0, 5.0, 0.0, 0.3)
    with MapDB.create(out + "/map.db") as db:
        kps = {s: MapKeypoints(scene_points(T, 32, rng), unit_descriptors(32, rng),
                               rng.uniform(0.2, 1.0, 32).astype(np.float32)) for s in (2, 4, 8)}
        db.add_frame(0, T, [camera()], kps)
    weights = fresh_weights(__import__("pathlib").Path(out) / "w.safetensors")
    with Localizer(out + "/map.db", weights) as a, Localizer(out + "/map.db", weights, LocalizerConfig()) as b:
        same = a.config == b.config
    print(json.dumps({"env_package": env_package == env0, "env": dict(os.environ) == env0_torch,
                      "threads": [threads0, torch.get_num_threads()], "same_config": same}))
''')


def test_import_and_localizer_leave_the_process_alone(tmp_path: Path) -> None:
    here = Path(__file__).parent
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(here)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["env_package"], "importing da4ad.visual_meas changed os.environ"
    assert got["env"], "importing the stages or constructing a Localizer changed os.environ"
    assert got["threads"][1] == got["threads"][0], f"torch threads changed: {got['threads']}"
    assert got["same_config"], "Localizer(map) and Localizer(map, config=LocalizerConfig()) differ"


def test_configure_process_sets_what_the_cli_asks() -> None:
    """da4ad.runtime.configure_process: the wait policy before torch loads, the thread count when
    given (a fresh interpreter, the CLI's order)."""
    script = textwrap.dedent('''
        import json, os
        os.environ.pop("OMP_WAIT_POLICY", None)
        from da4ad.runtime import configure_process
        configure_process()
        policy = os.environ.get("OMP_WAIT_POLICY")
        import torch
        configure_process(1)
        one = torch.get_num_threads()
        configure_process(2)
        print(json.dumps({"policy": policy, "threads": [one, torch.get_num_threads()]}))
    ''')
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got == {"policy": "PASSIVE", "threads": [1, 2]}
