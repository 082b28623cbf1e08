"""The Ray executor on a local Ray instance (2 CPUs): the local executor's outputs, a failing
scene reported while the other finishes, a killed worker's scene retried from its caches."""

from __future__ import annotations

import json
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import write_tiny_scene
from mapsam.cli import main
from mapsam.pipeline.config import RunConfig
from mapsam.pipeline.executor import ExecutorConfig
from mapsam.pipeline.layout import SceneRun
from mapsam.pipeline.run import RunJob, run_pipeline

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[cluster]'")
pytestmark = pytest.mark.slow
SIZE = (64, 48)
RAY = ExecutorConfig(executor="ray")
CLOCK = {"seconds", "seconds_per_frame", "ms_per_frame", "ms", "totals", "embedding_cache"}
"""Wall-clock fields (and the stage totals of seconds), and the embedding folder's hits: they
differ between any two runs, whatever the executor."""


@pytest.fixture(scope="module")
def ray_instance():
    ray.init(num_cpus=2, include_dashboard=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test's jobs
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two tiny scenes, an untrained DeepLab, and one local run over both scenes."""
    from mapsam.segmentation.checkpoint import save_checkpoint
    from mapsam.segmentation.model import build_model

    root = tmp_path_factory.mktemp("cluster")
    scenes = []
    for k in range(2):
        write_tiny_scene(root / f"room_{k}", n=6, size=SIZE, seed=k)
        scenes.append(root / f"room_{k}")
    ckpt = root / "tiny.pt"
    save_checkpoint(ckpt, build_model("mobilenet_v3_large", pretrained=False), "mobilenet_v3_large")
    local = root / "local"
    run_pipeline(scenes, local, config(ckpt))
    return scenes, ckpt, local


def config(ckpt: Path) -> RunConfig:
    cfg = RunConfig()
    cfg.frames.size = SIZE
    cfg.frames.every = 2
    cfg.network.checkpoint = ckpt
    cfg.map.voxel_size = 0.1
    return cfg


def without_clock(obj):
    if isinstance(obj, dict):
        return {k: None if k in CLOCK else without_clock(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [without_clock(v) for v in obj]
    return obj


def outputs(run: Path) -> dict[str, bytes]:
    """Every file of a run folder by path (JSON without its clock fields), less the marker."""
    files = {}
    for path in sorted(run.rglob("*")):
        name = str(path.relative_to(run))
        if not path.is_file() or name in (".mapsam.json", ".mapsam.lock"):
            continue
        data = path.read_bytes()
        if path.suffix == ".json":
            data = json.dumps(without_clock(json.loads(data))).encode()
        files[name] = data
    return files


def test_ray_writes_the_local_executors_outputs(ray_instance, inputs, tmp_path):
    scenes, ckpt, local = inputs
    run_pipeline(scenes, tmp_path / "ray", config(ckpt), RAY)
    mine, theirs = outputs(tmp_path / "ray"), outputs(local)
    assert sorted(mine) == sorted(theirs)
    assert any(name.endswith(".png") for name in mine) and "metrics.json" in mine
    assert [name for name in mine if mine[name] != theirs[name]] == []
    assert (tmp_path / "ray/config.json").read_bytes() == (local / "config.json").read_bytes()


def test_a_failing_scene_is_reported_and_the_other_finishes(ray_instance, inputs, tmp_path,
                                                            capsys):  # fmt: skip
    import shutil

    scenes, ckpt, _ = inputs
    broken = tmp_path / "broken"
    shutil.copytree(scenes[0], broken)
    (broken / "label-filt" / "2.png").write_bytes(b"not a png")  # read when evaluating
    out = tmp_path / "run"
    args = [str(broken), str(scenes[1]), "--checkpoint", str(ckpt), "--size", "64x48"]
    args += ["--every", "2", "--voxel", "0.1", "--executor", "ray", "--out", str(out)]
    assert main(["run", *args]) == 1
    err = capsys.readouterr().err
    assert "1 of 2 scenes failed" in err
    assert "broken: InputError: " in err and "label-filt/2.png" in err
    assert SceneRun(out, scenes[1].name).metrics.is_file()
    assert not SceneRun(out, "broken").metrics.exists()
    assert not (out / "metrics.json").exists(), "no summary that leaves a scene out"


@dataclass
class KilledOnce(RunJob):
    """The first attempt kills its worker while refining; the retry must find every earlier
    stage in the caches (it fails if it segments, integrates or renders again)."""

    marker: Path = Path()

    def run(self, scene_dir, models):
        import mapsam.refinement.encoder_pipeline as refinement
        from mapsam.mapping import SemanticMap
        from mapsam.segmentation.inference import Labeler

        saved = (refinement.refine, Labeler.predict, SemanticMap.integrate,
                 SemanticMap.render)  # fmt: skip
        if not self.marker.exists():
            self.marker.touch()
            real, calls = refinement.refine, []

            def killed_on_the_second_frame(*args, **kwargs):
                calls.append(1)
                if len(calls) == 2:
                    os.kill(os.getpid(), signal.SIGKILL)
                return real(*args, **kwargs)

            refinement.refine = killed_on_the_second_frame
        else:

            def recomputed(*args, **kwargs):
                raise AssertionError("the retry recomputed a cached stage")

            Labeler.predict = SemanticMap.integrate = SemanticMap.render = recomputed
        try:
            return super().run(scene_dir, models)
        finally:
            (refinement.refine, Labeler.predict, SemanticMap.integrate,
             SemanticMap.render) = saved  # fmt: skip


def test_a_killed_worker_is_retried_and_resumes(ray_instance, inputs, tmp_path, monkeypatch):
    scenes, ckpt, local = inputs
    marker = tmp_path / "killed"
    monkeypatch.setattr(
        "mapsam.pipeline.run.RunJob",
        lambda root, cfg, voxels: KilledOnce(root, cfg, voxels, marker=marker),
    )
    result = run_pipeline(scenes[:1], tmp_path / "run", config(ckpt), RAY)
    assert marker.exists(), "the first attempt ran and was killed"
    name = scenes[0].name
    expected = json.loads((local / name / "metrics.json").read_text())
    assert without_clock(result["scenes"][name]) == without_clock(expected)


def test_independent_adaptation_labels_on_ray_as_here(ray_instance, inputs, tmp_path):
    from mapsam.adaptation.config import AdaptConfig, ReplayConfig
    from mapsam.adaptation.layout import LABELS_DIR
    from mapsam.adaptation.sequence import adapt_sequence
    from mapsam.config import to_dict
    from mapsam.data.scene_config import SceneConfig
    from mapsam.io import write_json
    from mapsam.segmentation.config import TrainConfig

    scenes, ckpt, _ = inputs
    write_json(tmp_path / "pipeline.json", to_dict(config(ckpt)))
    cfg = AdaptConfig(
        mode="independent",
        pipeline_config=tmp_path / "pipeline.json",
        scene=SceneConfig(size=SIZE),
        train=TrainConfig(epochs=1, batch_size=2, device="cpu"),
        replay=ReplayConfig(replay=0, source_fraction=0),
        rounds=1,
    )
    runs = {
        name: adapt_sequence(scenes, ckpt, tmp_path / name, cfg, [], [], executor=executor)
        for name, executor in (("local", None), ("ray", RAY))
    }
    assert outputs(tmp_path / "ray" / LABELS_DIR) == outputs(tmp_path / "local" / LABELS_DIR)
    scores = {
        name: [(s["label_miou"], s["before"], s["after"]) for s in run["steps"]]
        for name, run in runs.items()
    }
    assert scores["ray"] == scores["local"] and len(scores["ray"]) == 2


def test_experiment_on_ray_records_what_it_records_here(ray_instance, inputs, tmp_path):
    import shutil

    from mapsam.pipeline.experiment import EXPERIMENT_FILE, ExperimentConfig, run_experiment

    scenes, ckpt, local = inputs
    exp = ExperimentConfig(voxels=[0.1], sam_sizes=["working"], strategies=["calc"],
                           ablations=False)  # fmt: skip
    records = {}
    for name, executor in (("local", None), ("ray", RAY)):
        shutil.copytree(local, tmp_path / name)  # the local run's stages: the cell reuses them
        run_experiment(scenes, tmp_path / name, config(ckpt), exp, executor)
        records[name] = json.loads((tmp_path / name / EXPERIMENT_FILE).read_text())
    assert list(records["ray"]["scenes"]) == [s.name for s in scenes]
    assert json.dumps(without_clock(records["ray"])) == json.dumps(without_clock(records["local"]))
