"""Reader of the parity scenes S1 / S2 (``shared/data/parity/scene_<name>.npz``: the inputs the
original model was run on to make the parity oracles) as scene records, for tests, the overfit
check and benchmarks. The npz keys are the original's names; they are mapped onto the schema's."""

from __future__ import annotations

import os
import pathlib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def parity_dir() -> pathlib.Path:
    """``$EPD_SHARED/data/parity``, default ``<repo>/../shared/data/parity``."""
    shared = pathlib.Path(os.environ.get("EPD_SHARED", REPO.parent / "shared"))
    return shared / "data" / "parity"


def parity_record(
    name: str,
    max_agents: int | None = None,
    max_map: int | None = None,
    folder: str | pathlib.Path | None = None,
) -> dict:
    """The parity scene ``name`` ("S1"/"S2") as a scene record, optionally truncated.

    Only the fixed-size fields the model, loss and sampler read are filled (plus frames).

    Raises:
      FileNotFoundError: naming the missing file.
    """
    path = pathlib.Path(folder or parity_dir()) / f"scene_{name}.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: parity scene not found (shared/data/parity)")
    z = np.load(path)
    a = z["agent_x"].shape[0] if max_agents is None else max_agents
    m = z["map_mapel_cps"].shape[0] if max_map is None else max_map
    rot = z["global_R"]
    return {
        "agent_valid": np.ones(a, bool),
        "agent_type": z["agent_object_type"][:a].astype(np.int32),
        "agent_category": z["agent_track_category"][:a].astype(np.int32),
        "agent_x": z["agent_x"][:a].astype(np.float32),
        "agent_y": z["agent_y"][:a].astype(np.float32),
        "agent_x_mask": z["agent_timestep_x_mask"][:a].astype(bool),
        "agent_y_mask": z["agent_timestep_y_mask"][:a].astype(bool),
        "agent_time_window": z["agent_time_window"][:a].astype(np.float32),
        "agent_cps_hist": z["agent_cps_mean"][:a].astype(np.float32),
        "agent_cps_fut": z["agent_cps_mean_fut"][:a].astype(np.float32),
        "map_valid": np.ones(m, bool),
        "map_cps": z["map_mapel_cps"][:m].astype(np.float32),
        "map_type": z["map_mapel_type"][:m].astype(np.int32),
        "global_origin": z["global_origin"].astype(np.float64),
        "global_theta": np.float64(np.arctan2(rot[1, 0], rot[0, 0])),
    }
