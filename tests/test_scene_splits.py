"""The A2 test split (history only): records keep the fixed sizes, with no future and no fit."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from data_prep import priors as priors_mod
from data_prep.scene import prepare_scenario
from epd_jax.schema import SceneSizes, validate_record

SCEN = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _history_only_copy(src_dir, dst_dir):
    dst_dir.mkdir()
    table = pq.read_table(src_dir / f"scenario_{SCEN}.parquet")
    keep = pa.compute.less(table["timestep"], 50)
    table = table.filter(keep)
    n = table.num_rows
    table = table.set_column(
        table.schema.get_field_index("num_timestamps"),
        "num_timestamps",
        pa.array(np.full(n, 50, np.int64)),
    )
    start = table["start_timestamp"].to_numpy()
    table = table.set_column(
        table.schema.get_field_index("end_timestamp"), "end_timestamp", pa.array(start + 4.9e9)
    )
    pq.write_table(table, dst_dir / f"scenario_{SCEN}.parquet")
    for f in src_dir.glob("*.json"):
        (dst_dir / f.name).write_bytes(f.read_bytes())


def test_test_split_record(shared, tmp_path):
    src = shared("data", "real", "argoverse2", "motion_forecasting", SCEN)
    pri = priors_mod.load_priors(shared("data", "priors"), "argoverse2")
    sizes = SceneSizes(max_agents=64, max_map_elements=128)
    full, _ = prepare_scenario(src, pri, sizes, split="val")
    _history_only_copy(src, tmp_path / SCEN)
    rec, _ = prepare_scenario(tmp_path / SCEN, pri, sizes, split="test")
    validate_record(rec, sizes)
    assert not rec["agent_y_mask"].any() and not rec["agent_has_future_fit"].any()
    np.testing.assert_array_equal(rec["agent_cps_fut"], 0.0)
    # the history side is unchanged by dropping the future rows
    np.testing.assert_array_equal(rec["agent_x"], full["agent_x"])
    np.testing.assert_allclose(rec["agent_cps_hist"], full["agent_cps_hist"], atol=1e-6)
    np.testing.assert_allclose(
        rec["timestamps"][50:] - rec["timestamps"][49], np.arange(1, 61) * 0.1, atol=1e-6
    )
