"""experiments.tools.profile_step's HLO parsing (hand case): op names map to output shapes and
sources."""

from experiments.tools.profile_step import _op_table

HLO = """
ENTRY %main.5 (q.1: f32[32,50,8,16]) -> f32[32,50,8,16] {
  %transpose_copy_fusion.1 = f32[50,8,32,16]{3,2,1,0} fusion(%q.1), kind=kLoop, calls=%fc.2, metadata={op_name="q"}
  %ynn_fusion = f32[50,8,32,16]{3,2,1,0} fusion(%c.9, %r.1), kind=kCustom, calls=%fc, metadata={op_name="jit(f)/reduce_sum" stack_frame_id=5}
  ROOT %copy.2 = f32[32,50,8,16]{3,2,1,0} copy(%t.3)
}
"""


def test_op_table_hand_case():
    t = _op_table(HLO)
    assert t["ynn_fusion"] == ("f32[50,8,32,16]{3,2,1,0}", "jit(f)/reduce_sum")
    assert t["transpose_copy_fusion.1"] == ("f32[50,8,32,16]{3,2,1,0}", "q")
    assert t["copy.2"] == ("f32[32,50,8,16]{3,2,1,0}", "")
    assert "main.5" not in t  # the computation header is not an op
