"""Reliability: every file reader of the library refuses a code-running pickle (the marker file it would create
never appears) with the library's ArtifactError naming the file, whether it is named like a 0.1 ``.pt`` file (the
restricted unpickler refuses it) or renamed ``.safetensors`` (never unpickled); genuine files still load."""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from sdeoc_torch.artifacts import load_controller, load_module, load_value, read_artifact_info, save_controller
from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.errors import ArtifactError
from sdeoc_torch.operators.generators import TransferGenerators
from sdeoc_torch.pipelines import Pipeline, Reporter, Stage, StreamStage
from sdeoc_torch.systems import ScalarKPI


class _Boom:
    """Unpickling this runs code that creates a marker file."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def _evil_files(tmp_path: Path, marker: Path, wrapper: dict) -> list[Path]:
    """The attack inside a genuine torch.save zip (next to plausible keys) and as a raw legacy pickle."""
    zipped = tmp_path / "evil_zip.pt"
    torch.save({**wrapper, "payload": _Boom(str(marker))}, zipped)
    raw = tmp_path / "evil_raw.pt"
    raw.write_bytes(pickle.dumps(_Boom(str(marker)), protocol=2))
    return [zipped, raw]


def _renamed(files: list[Path]) -> list[Path]:
    """The same bytes under a ``.safetensors`` name."""
    out = []
    for f in files:
        g = f.with_name(f.stem + "_renamed.safetensors")
        g.write_bytes(f.read_bytes())
        out.append(g)
    return out


def test_payload_is_live(tmp_path):
    # the check below can fail: a plain unpickle of the payload does create its marker
    probe = tmp_path / "probe.txt"
    pickle.loads(pickle.dumps(_Boom(str(probe))))
    assert probe.read_text() == "pwned"


_ARTIFACT_WRAPPER = {"format": "sdeoc_torch.artifact", "version": 1, "spec": "{}", "tensors": {}}


@pytest.mark.parametrize("reader", [load_controller, load_value, load_module, read_artifact_info],
                         ids=["load_controller", "load_value", "load_module", "read_artifact_info"])
def test_artifact_readers_refuse_code(tmp_path, reader):
    marker = tmp_path / "marker.txt"
    evil = _evil_files(tmp_path, marker, _ARTIFACT_WRAPPER)
    for f in evil:
        with pytest.raises(ArtifactError, match=rf"{f.name}.*(refused|not a readable|unsafe)"):
            reader(f)
        assert not marker.exists()
    for f in _renamed(evil):
        with pytest.raises(ArtifactError, match=rf"{f.name} is not a safetensors file"):
            reader(f)
        assert not marker.exists()


def test_transfer_generators_load_refuses_code_and_reads_genuine(tmp_path):
    marker = tmp_path / "marker.txt"
    evil = _evil_files(tmp_path, marker, {"M0": torch.zeros(2, 2), "Mg": torch.zeros(1, 2, 2), "meta": "{}"})
    for f in evil:
        with pytest.raises(ArtifactError, match="cannot load TransferGenerators"):
            TransferGenerators.load(f)
        assert not marker.exists()
    for f in _renamed(evil):
        with pytest.raises(ArtifactError, match=rf"{f.name} is not a safetensors file"):
            TransferGenerators.load(f)
        assert not marker.exists()
    g = torch.Generator().manual_seed(0)
    tg = TransferGenerators(M0=torch.randn(3, 3, generator=g, dtype=torch.float64),
                            Mg=torch.randn(1, 3, 3, generator=g, dtype=torch.float64), kind="pf", dt=0.01,
                            estimator="edmd")
    tg.save(tmp_path / "ok.safetensors")
    back = TransferGenerators.load(tmp_path / "ok.safetensors")
    assert torch.equal(back.M0, tg.M0) and torch.equal(back.Mg, tg.Mg)


def test_genuine_controller_still_loads(tmp_path):
    k = LinearFeedback(torch.tensor([[1.5, -0.5]], dtype=torch.float64))
    save_controller(k, tmp_path / "c.safetensors")
    x = torch.tensor([[1.0, 2.0], [-3.0, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(load_controller(tmp_path / "c.safetensors")(x), -x @ torch.tensor([[1.5], [-0.5]],
                                                                                     dtype=torch.float64))


# ------------------------------------------------------------------------------ Lightning checkpoint resume
class _SumAcc:
    def __init__(self) -> None:
        self.s = torch.zeros((), dtype=torch.float64)
        self.updates = 0

    def update(self, chunk) -> None:
        self.s = self.s + chunk.y.sum()
        self.updates += 1

    def state_dict(self) -> dict:
        return {"s": self.s.clone(), "updates": self.updates}

    def load_state_dict(self, st: dict) -> None:
        self.s, self.updates = st["s"].clone(), int(st["updates"])


class _StreamOnly(Pipeline):
    def __init__(self, acc: dict[str, _SumAcc]) -> None:
        super().__init__()
        self.acc = acc

    def method_stages(self, system, reporter) -> Iterator[Stage]:
        sampler = OneStepSampler(system, 0.01, 64, 4, seed=3, max_chunk_elements=16 * 4)
        yield StreamStage("data", sampler, {"zero": "zero"}, self.acc, finish=lambda: {})
        self.controller = LinearFeedback(torch.ones(1, 1))


def test_lightning_resume_refuses_code_running_checkpoint(tmp_path):
    from sdeoc_torch.lightning import TrainerOptions, run_with_trainer
    from sdeoc_torch.lightning.runner import check_checkpoint

    system = ScalarKPI()
    opts = TrainerOptions(enable_progress_bar=False, checkpoint_every_n_steps=1)
    acc = {"zero": _SumAcc()}
    run_with_trainer(_StreamOnly(acc), system, tmp_path, Reporter(), options=opts)
    last = tmp_path / "checkpoints" / "00_data" / "last.ckpt"
    assert last.is_file()
    check_checkpoint(last)  # a genuine checkpoint passes the safe loader
    full = acc["zero"].s.clone()
    # a genuine resume of the finished stage replays the saved sums
    acc2 = {"zero": _SumAcc()}
    opts.resume = True
    run_with_trainer(_StreamOnly(acc2), system, tmp_path, Reporter(), options=opts)
    assert torch.equal(acc2["zero"].s, full) and acc2["zero"].updates == 4

    marker = tmp_path / "marker.txt"
    genuine = torch.load(last, weights_only=True)
    for evil in _evil_files(tmp_path, marker, {"sdeoc_stage": genuine["sdeoc_stage"]}):
        last.write_bytes(evil.read_bytes())
        with pytest.raises(ArtifactError, match="refused by the safe loader"):
            run_with_trainer(_StreamOnly({"zero": _SumAcc()}), system, tmp_path, Reporter(), options=opts)
        assert not marker.exists()
    # a foreign (safe) file in its place is refused too, not half-restored
    torch.save({"state_dict": {}}, last)
    with pytest.raises(ArtifactError, match="not an sdeoc_torch stage checkpoint"):
        run_with_trainer(_StreamOnly({"zero": _SumAcc()}), system, tmp_path, Reporter(), options=opts)
