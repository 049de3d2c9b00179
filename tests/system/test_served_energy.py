"""The energy experiment with a served model learns: its rounds train a local copy of the
bundled model and the adapter reaches the server, which then scores like the tuned local copy.

A real llama-cpp-python server (float32 copy of the bundled GGUF, so quantization error does not
hide a wrong adapter) managed by the test, so it can be restarted with the LoRA; the runner
(``Experiment.lm``) on two days with a round due after the first. The reference is the local
copy itself (transformers + peft), independent of the HTTP path and of the GGUF conversion.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest


def _need(module: str, hint: str) -> None:
    if importlib.util.find_spec(module) is None:
        if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no"):
            pytest.fail(f"CI must run this test, but {module} is not installed ({hint})", pytrace=False)
        pytest.skip(f"{module} is not installed ({hint})")


@pytest.mark.server
@pytest.mark.model
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_served_energy_run_trains_locally_and_the_server_scores_with_the_adapter(tmp_path: Path) -> None:
    for module, hint in (("llama_cpp", "make server"), ("pvlib", "the energy extra"), ("torch", "the llm extra")):
        _need(module, hint)
    from instructmpc.experiments.energy import EnergyConfig, Experiment, build_data
    from instructmpc.experiments.energy.runner import Journal
    from instructmpc.l2d.hf import HFCausalLMBackend
    from instructmpc.l2d.served import ServedBackend
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    cfg = EnergyConfig(days=2, seed=3, dpo_threshold=8, dpo_steps=3)
    exp = Experiment(cfg, build_data(cfg))
    with LlamaServerProcess(ServeSettings(port=0, threads=2, dequantize=True), ready_timeout=180) as proc:
        backend = ServedBackend(proc.url, process=proc)
        info = exp.lm(Journal(tmp_path / "lm_days.jsonl"), tmp_path / "loop", show=False, log=lambda s: None,
                      model=backend)  # fmt: skip
        joint = info["joint"]
        assert info["rounds_done"] >= 1, info  # a round ran after the first day
        local = exp.train_backend(joint)
        assert isinstance(local, HFCausalLMBackend) and local.version > 0  # it holds the tuned weights
        assert joint.backend is backend and proc.settings.lora_path is not None  # the server took the adapter
        assert proc.settings.lora_path.endswith(".gguf")

        probe = list(dict.fromkeys(c.text for c in exp.data.contexts.values()))
        served = joint.module_probabilities(probe)
        tuned = {name: m.with_backend(local).probabilities(probe) for name, m in joint.modules.items()}
        base = HFCausalLMBackend(None)
        untuned = {name: m.with_backend(base).probabilities(probe) for name, m in joint.modules.items()}
    for name in joint.modules:
        moved = np.abs(tuned[name] - untuned[name]).max()
        diff = np.abs(served[name] - tuned[name]).max()
        print(f"{name}: served vs local tuned max |dp| = {diff:.5f}; tuning moved p by {moved:.4f}")
        np.testing.assert_allclose(served[name], tuned[name], atol=5e-3)
    # the round changed something, so the agreement above says the adapter is on the server
    assert max(np.abs(tuned[n] - untuned[n]).max() for n in joint.modules) > 2e-2
