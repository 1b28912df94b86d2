"""``bench/attention.py``: it finds the step's attention calls and times both paths for each."""

from stemvla.modules.attention import sdpa_only
from tests.bench._load import load_bench


def test_records_every_kind_of_attention_call_of_a_training_step_and_tables_them(capsys) -> None:
    bench = load_bench("attention")
    step = bench.training_step("tiny", batch=2)
    calls = bench.attention_calls(step)
    kinds = {kind for _, _, kind, _ in calls}
    assert {"none", "bool", "float"} <= kinds  # ViT/DiT, VideoFormer/resampler masks, GPT-2's 4-D mask
    assert len(calls) >= 5  # distinct shapes: ViT, GPT-2, DiT, VideoFormerNet, resamplers
    with sdpa_only():  # the bench's "SDPA everywhere" variant really bypasses the matmul path
        assert not bench.attention_calls(step)
    bench.per_call_table(calls, rounds=1)
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| [")]
    assert len(rows) == len(calls)
