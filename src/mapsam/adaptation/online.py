"""The online loop: frames in one at a time; segment, map, label keyframes, fine-tune, swap.

``OnlineLoop.push(frame)`` labels the frame with the live model, integrates every k-th frame
into the semantic map, and on keyframes ray casts the map and refines the pseudo-label with SAM
into a training label. Every N frames a training round (a few optimizer steps on the keyframes
gathered so far) starts on the trainer's own copy of the network, in a background thread, so
``push`` never waits for it; when a round ends, what it trained is swapped in at the start of
the next ``push``. With ``background=False`` a round runs inside ``push`` instead (interleaved:
slower intake, but the same result on every run).

As ``mapsam adapt``'s default recipe, a round trains only the stream's domain's own parameters
(``train_params`` bn or bn-head, :mod:`mapsam.segmentation.bn_domains`): the live model's own
tensors stay the source's, and the domain's set is what a round hands over and what the live
Labeler applies at inference. So the source network runs on every scored GT frame beside the
live one at the cost of one forward pass, with no second copy, and the gain is measured on the
same frames.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import threading
from collections import deque
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from mapsam import labels as nyu40
from mapsam.adaptation.config import OnlineConfig, OnlineRunConfig
from mapsam.adaptation.scores import TeacherTally
from mapsam.data.frame import Frame
from mapsam.errors import InputError
from mapsam.evaluation import ConfusionMatrix
from mapsam.mapping import MapConfig, RenderConfig, SemanticMap
from mapsam.refinement import RefineConfig, refine_image
from mapsam.segmentation.bn_domains import (
    BNState,
    apply_bn_state,
    bn_state,
    domain_rates,
    settle_statistics,
    train_domain_only,
)
from mapsam.segmentation.dataset import augmented, class_mixed, network_pair
from mapsam.segmentation.inference import Labeler
from mapsam.segmentation.model import image_batches
from mapsam.segmentation.train import class_weights, make_optimizer, train_mode, train_step


@dataclass
class OnlineStatus:
    """Counters of the loop (what tests and the status line read)."""

    frames_in: int = 0
    skipped_pose: int = 0
    integrated: int = 0
    keyframes: int = 0
    rounds_started: int = 0
    rounds_done: int = 0
    model_swaps: int = 0
    frames_while_training: int = 0
    """Frames taken in while a background round was running: intake did not wait for it."""
    map_blocks: int = 0
    last_loss: float | None = None
    scored_frames: int = 0
    miou: float | None = None
    """mIoU (%) of the live model over the GT frames scored so far (every eval_every-th)."""
    source_miou: float | None = None
    """mIoU (%) of the source model (the starting network) over the same frames."""
    label_miou: float | None = None
    """mIoU (%) of the training labels of the keyframes that have GT (unlabelled pixels counted
    as misses): what the rounds learn."""
    keyframe_live_miou: float | None = None
    """mIoU (%) of the live model on those keyframes as they came in: a round can only teach
    where ``label_miou`` is above it (the teacher's margin)."""
    label_coverage: float | None = None
    """% of those keyframes' GT pixels that their training labels cover."""
    label_miou_covered: float | None = None
    """The training labels' mIoU (%) on the pixels they cover."""
    keyframe_live_miou_covered: float | None = None
    """The live model's on the same pixels: the teacher's margin without the pixels the young
    map has not seen (:class:`mapsam.adaptation.scores.TeacherTally`)."""

    def line(self) -> str:
        parts = [
            f"frames {self.frames_in}",
            f"map {self.map_blocks} blocks",
            f"keyframes {self.keyframes}",
            f"rounds {self.rounds_done}/{self.rounds_started}",
        ]
        if self.last_loss is not None:
            parts.append(f"loss {self.last_loss:.3f}")
        if self.miou is not None and self.source_miou is not None:
            parts.append(f"mIoU {self.miou:.1f} (source {self.source_miou:.1f})")
        return " | ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ScoredFrame:
    """One scored GT frame: its position in the stream and both models' confusion matrices."""

    index: int
    live: ConfusionMatrix
    source: ConfusionMatrix

    def to_dict(self) -> dict[str, Any]:
        """Both scores, and the matrices as [gt, predicted, pixels] triples (the nonzero
        cells), so that the mIoU over any part of the stream can be summed up again."""
        return {
            "frame": self.index,
            "live_miou": 100 * self.live.miou,
            "source_miou": 100 * self.source.miou,
            "live": _cells(self.live),
            "source": _cells(self.source),
        }


def _cells(cm: ConfusionMatrix) -> list[list[int]]:
    gt, pred = np.nonzero(cm.matrix)
    return [[int(g), int(p), int(cm.matrix[g, p])] for g, p in zip(gt, pred, strict=True)]


def from_cells(cells: list[list[int]]) -> ConfusionMatrix:
    """The confusion matrix of :meth:`ScoredFrame.to_dict`'s triples."""
    cm = ConfusionMatrix()
    for g, p, n in cells:
        cm.matrix[g, p] += n
    return cm


def last_part(scored: list[dict[str, Any]], frames: int, share: float = 1 / 3) -> dict[str, Any]:
    """Live and source mIoU (%) over the scored frames in the last ``share`` of a stream of
    ``frames`` (records of :meth:`ScoredFrame.to_dict`): where adaptation has had its time."""
    first = frames - int(frames * share)
    part = [s for s in scored if s["frame"] >= first]
    live, source = ConfusionMatrix(), ConfusionMatrix()
    for s in part:
        live, source = live + from_cells(s["live"]), source + from_cells(s["source"])
    if not part:
        return {"from_frame": first, "scored_frames": 0, "live": None, "source": None, "gain": None}
    lm, sm = 100 * live.miou, 100 * source.miou
    return {"from_frame": first, "scored_frames": len(part), "live": lm, "source": sm,
            "gain": lm - sm}  # fmt: skip


class Trainer:
    """Owns the training copy of the network and its optimizer across rounds; each step is
    ``fit``'s (:func:`mapsam.segmentation.train.train_step`). The learning rate stays at
    ``lr`` (``bn_lr`` / ``head_lr`` for per-domain parameters): a stream has no known length
    for a schedule to decay over. With ``params`` (the domain's own, see
    :func:`mapsam.segmentation.bn_domains.train_domain_only`) only those train and a round
    returns the domain's set (:func:`bn_state`) instead of every weight. Batch-norm statistics
    follow the stream's batches (``bn`` domain) or, under ``bn`` blend, are set at the start
    of each round from the whole buffer, a share of the way from the starting ones, and held
    while it trains (as ``mapsam adapt --bn blend``)."""

    def __init__(
        self,
        model: nn.Module,
        cfg: OnlineConfig,
        device: torch.device,
        start: BNState | None = None,
    ) -> None:
        self.model = copy.deepcopy(model).to(device)
        self.cfg = cfg
        self.device = device
        self.params = train_domain_only(self.model, cfg.train_params)
        if start is not None:  # go on from the domain's set of an earlier run
            apply_bn_state(self.model, start)
        # what each round's statistics blend from, under bn blend
        self.prior = bn_state(self.model) if cfg.bn == "blend" else None
        rates = domain_rates(self.model, self.params, cfg.bn_lr, cfg.head_lr)
        self.optimizer = make_optimizer(self.model, cfg.train, rates)
        self.rounds = 0

    def domain_state(self) -> BNState:
        """The domain's set as the training copy holds it now."""
        return bn_state(self.model, self.params)

    def run_round(self, samples: list[tuple[np.ndarray, np.ndarray]]) -> tuple[dict, float]:
        """``round_steps`` steps on batches drawn from ``samples``; returns what the live model
        takes (every weight, or the domain's set) and the mean loss."""
        cfg = self.cfg
        rng = np.random.default_rng([cfg.train.seed, self.rounds, 3])
        self.rounds += 1
        weights = None
        if cfg.train.loss == "balanced":
            counts = sum(
                np.bincount(lab.ravel(), minlength=nyu40.NUM_CLASSES + 1) for _, lab in samples
            )
            weights = class_weights(counts).to(self.device)
        batch = min(cfg.train.batch_size, len(samples))  # >= 2 (OnlineConfig.validate)
        train = cfg.train
        if cfg.bn == "blend":  # the buffer's statistics, a share of the way from the prior's
            apply_bn_state(self.model, self.prior)
            images = [rgb for rgb, _ in samples]
            if len(images) >= 2:
                settle_statistics(
                    self.model, image_batches(images, batch, self.device), cfg.stats_share
                )
            train = dataclasses.replace(train, freeze_bn=True)
        train_mode(self.model, train)
        losses = []

        def forward(x: torch.Tensor) -> torch.Tensor:
            return self.model(x)["out"]

        for _ in range(cfg.round_steps):
            picks = rng.choice(len(samples), batch, replace=len(samples) < batch)
            pairs = [network_pair(*class_mixed(augmented(samples[int(i)], cfg.augment, rng),
                                               int(i), len(samples), samples.__getitem__,
                                               cfg.augment, rng))
                     for i in picks]  # fmt: skip
            x = torch.stack([p[0] for p in pairs]).to(self.device)
            y = torch.stack([p[1] for p in pairs]).to(self.device)
            loss = train_step(forward, self.optimizer, x, y, weights)
            if loss is not None:
                losses.append(loss)
        if self.params:
            state = self.domain_state()
        else:
            state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        return state, float(np.mean(losses)) if losses else float("nan")


class OnlineLoop:
    """Streaming adaptation over frames pushed one at a time (see the module).

    ``domain`` names the stream's domain (default ``cfg.domain``); where ``bn_domains`` (a
    checkpoint's) hold its set, per-domain training goes on from it, and the others are kept
    as they are (:attr:`bn_domains` is what model.pt stores)."""

    def __init__(
        self,
        model: nn.Module,
        sam: Any,
        cfg: OnlineConfig | None = None,
        map_cfg: MapConfig | None = None,
        refine_cfg: RefineConfig | None = None,
        device: torch.device | str = "cpu",
        bn_domains: dict[str, BNState] | None = None,
        domain: str | None = None,
    ) -> None:
        self.cfg = (cfg or OnlineConfig()).validate()
        self.device = torch.device(device)
        self.domain = domain or self.cfg.domain
        domains = dict(bn_domains or {})
        per_domain = self.cfg.train_params != "all"
        self.trainer = Trainer(
            model, self.cfg, self.device, domains.get(self.domain) if per_domain else None
        )
        if per_domain:  # one network: the source's tensors, the domain's set applied on top
            domains[self.domain] = self.trainer.domain_state()
            self.labeler = Labeler(
                model, self.device, batch_size=1, bn_domains=domains, domain=self.domain
            )
            self.source = Labeler(model, self.device, batch_size=1)
        else:  # the live model's weights move: the source needs a copy of its own
            self.labeler = Labeler(model, self.device, batch_size=1)
            self.source = Labeler(copy.deepcopy(model), self.device, batch_size=1)
        self.sam = sam
        self.refine_cfg = refine_cfg or RefineConfig()
        self.map = SemanticMap(map_cfg, self.device)
        self.buffer: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.cfg.buffer)
        self.status = OnlineStatus()
        self.scored: list[ScoredFrame] = []
        self._confusion = ConfusionMatrix()
        self._source_confusion = ConfusionMatrix()
        self._teacher = TeacherTally()
        self._keyframe_confusion = ConfusionMatrix()
        self._thread: threading.Thread | None = None
        self._pending: dict | None = None
        self._lock = threading.Lock()
        self._since_round = 0
        self._error: BaseException | None = None
        if self.cfg.labels == "refined" and sam is None:
            raise ValueError("refined labels need a SAM segmenter (sam=None given)")

    @property
    def model(self) -> nn.Module:
        """The live model (what labels incoming frames, with :attr:`bn_domains`' set of
        :attr:`domain` applied under per-domain training)."""
        return self.labeler.model

    @property
    def bn_domains(self) -> dict[str, BNState]:
        """The per-domain sets the live model uses (the stream's domain's: the last round's)."""
        return self.labeler.bn_domains

    @property
    def training(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def push(self, frame: Frame) -> np.ndarray:
        """Take one frame; returns the live model's labels for it (H,W uint8 NYU40)."""
        self._swap_in()
        st, cfg = self.status, self.cfg
        n = st.frames_in
        st.frames_in += 1
        if self.training:
            st.frames_while_training += 1
        pred = self.labeler.predict(frame.rgb)
        labels, confidence = pred.labels[0], pred.confidence[0]
        if frame.has_gt and (st.scored_frames == 0 or n % cfg.eval_every == 0):
            self._score(n, labels, frame)
        if not frame.has_valid_pose:
            st.skipped_pose += 1
        else:
            if n % cfg.integrate_every == 0:
                if self.map.integrate(
                    frame.depth, frame.K_depth, frame.pose, labels, confidence=confidence
                ):
                    st.integrated += 1
                st.map_blocks = self.map.grid.count
            if n % cfg.keyframe_every == 0 and st.integrated:
                self._add_keyframe(frame, labels)
        self._since_round += 1
        if (
            self._since_round >= cfg.train_every
            and len(self.buffer) >= cfg.min_keyframes
            and not self.training
        ):
            self._start_round()
        return labels

    def _score(self, n: int, labels: np.ndarray, frame: Frame) -> None:
        """Score the live labels and the source model's on the same frame."""
        source = self.source.predict(frame.rgb).labels[0]
        live_cm = ConfusionMatrix().update(labels, frame.gt)
        scored = ScoredFrame(n, live_cm, ConfusionMatrix().update(source, frame.gt))
        self.scored.append(scored)
        self._confusion += scored.live
        self._source_confusion += scored.source
        st = self.status
        st.scored_frames += 1
        st.miou = 100 * self._confusion.miou
        st.source_miou = 100 * self._source_confusion.miou

    def _add_keyframe(self, frame: Frame, live: np.ndarray) -> None:
        rendered = self.map.render_pseudo_labels(
            frame.K_color, frame.pose, frame.color_size, RenderConfig()
        )
        target = rendered.label
        if self.cfg.labels == "refined":
            target = refine_image(self.sam, frame.rgb, target, self.refine_cfg).labels
        if target.any():
            self.buffer.append((frame.rgb, target))
            self.status.keyframes += 1
            if frame.has_gt:
                st = self.status
                self._teacher.update(target, live, frame.gt)
                self._keyframe_confusion.update(live, frame.gt)
                teacher = self._teacher.scores()
                st.label_miou, st.label_coverage = teacher["label_miou"], teacher["label_coverage"]
                st.label_miou_covered = teacher["label_miou_covered"]
                st.keyframe_live_miou_covered = teacher["network_miou_covered"]
                st.keyframe_live_miou = 100 * self._keyframe_confusion.miou

    def _start_round(self) -> None:
        # A round that finished since this push began goes live first: the next one's result
        # would otherwise replace it unseen.
        self._swap_in()
        self._since_round = 0
        self.status.rounds_started += 1
        samples = list(self.buffer)
        if not self.cfg.background:
            self._finish_round(*self.trainer.run_round(samples))
            self._swap_in()
            return

        def work() -> None:
            try:
                self._finish_round(*self.trainer.run_round(samples))
            except BaseException as e:  # re-raised in the caller's thread by _swap_in
                self._error = e

        self._thread = threading.Thread(target=work, name="mapsam-train", daemon=True)
        self._thread.start()

    def _finish_round(self, state: dict, loss: float) -> None:
        with self._lock:
            self._pending = state
            self.status.rounds_done += 1
            self.status.last_loss = loss

    def _swap_in(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError("a background training round failed") from error
        with self._lock:
            state, self._pending = self._pending, None
        if state is not None:
            if self.trainer.params:
                self.bn_domains[self.domain] = state
            else:
                self.model.load_state_dict(state)
                self.model.eval()
            self.status.model_swaps += 1

    def close(self) -> OnlineStatus:
        """Wait for a running round and swap its weights in; returns the final status."""
        if self._thread is not None:
            self._thread.join()
        self._swap_in()
        return self.status


class StreamWatch(Protocol):
    """What watches a stream go by (the Rerun log of ``mapsam online --rerun``)."""

    def frame(self, n: int, frame: Frame, live: np.ndarray, loop: OnlineLoop) -> None: ...

    def close(self, loop: OnlineLoop) -> None: ...


def run_online(
    run_cfg: OnlineRunConfig,
    source_path: str | Path,
    out: Path,
    max_frames: int | None = None,
    watch: Callable[[str], AbstractContextManager[StreamWatch]] | None = None,
) -> dict[str, Any]:
    """Stream the scene folder or bag at ``source_path`` once through the loop into the owned
    folder ``out``: the adapted model, the map and the record (:mod:`mapsam.adaptation.layout`);
    returns the record. Every setting is checked before a frame is read. ``watch(domain)``, when
    given, opens what sees every frame go by."""
    from mapsam.adaptation.layout import MODEL_FILE, ONLINE_KIND, ONLINE_RECORD
    from mapsam.adaptation.sequence import save_model
    from mapsam.config import to_dict
    from mapsam.data.scannet import Scene
    from mapsam.data.stream_source import open_stream
    from mapsam.device import pick_device, seed_everything
    from mapsam.io import write_json
    from mapsam.output_folder import owned_folder
    from mapsam.pipeline.layout import MAP_FILE, MESH_FILE
    from mapsam.progress import progress
    from mapsam.refinement.backends import build_sam
    from mapsam.segmentation.bn_domains import SOURCE, apply_bn_state, resolve_domain, scene_domain
    from mapsam.segmentation.checkpoint import load_checkpoint

    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {max_frames}")
    cfg = run_cfg.validate().online
    source = open_stream(source_path, run_cfg.scene, run_cfg.topics, run_cfg.sync)
    device = pick_device(cfg.train.device)
    seed_everything(cfg.train.seed)
    ckpt = load_checkpoint(run_cfg.checkpoint, device=device)
    domain = scene_domain(source) if isinstance(source, Scene) else cfg.domain
    domains = dict(ckpt.bn_domains)
    wanted = run_cfg.bn_domain
    if wanted == "auto":
        wanted = domain if domain in domains else SOURCE
    start = resolve_domain(domains, wanted)  # an unknown name is refused, listing those held
    if cfg.train_params == "all":  # the live model trains on from the set picked
        if start != SOURCE:
            apply_bn_state(ckpt.model, domains[start])
    elif start == SOURCE:  # the stream's domain starts from the source's own tensors
        domains.pop(domain, None)
    else:
        domains[domain] = domains[start]
    sam = build_sam(run_cfg.sam) if cfg.labels == "refined" else None
    watching = watch(domain or "stream") if watch is not None else contextlib.nullcontext()
    with owned_folder(out, ONLINE_KIND), watching as shown:
        loop = OnlineLoop(
            ckpt.model, sam, cfg, run_cfg.map, run_cfg.refine, device, domains, domain
        )
        rounds: list[dict] = []
        frames = itertools.islice(source, max_frames)
        total = min(len(source), max_frames or len(source))  # type: ignore[arg-type]
        for n, frame in enumerate(progress(frames, "online", total=total, status=loop.status.line)):
            done = loop.status.rounds_done
            live = loop.push(frame)
            if shown is not None:
                shown.frame(n, frame, live, loop)
            if loop.status.rounds_done > done:
                rounds.append(loop.status.to_dict())
        status = loop.close()
        if shown is not None:
            shown.close(loop)
        kept = loop.bn_domains if cfg.train_params != "all" else {}
        save_model(out / MODEL_FILE, loop.model, ckpt.backbone, to_dict(run_cfg), kept,
                   status.to_dict())  # fmt: skip
        loop.map.save(out / MAP_FILE)
        loop.map.to_mesh().write_ply(out / MESH_FILE)
        scored = [s.to_dict() for s in loop.scored]
        record = {
            "source": str(Path(source_path).resolve()),
            "checkpoint": str(run_cfg.checkpoint.resolve()),
            "domain": domain,
            "started_from": start,
            "config": to_dict(run_cfg),
            "status": status.to_dict(),
            "last_third": last_part(scored, status.frames_in),
            "rounds": rounds,
            "scored": scored,
        }
        write_json(out / ONLINE_RECORD, record)
    return record
