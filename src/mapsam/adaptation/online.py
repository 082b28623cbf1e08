"""The online loop: frames in one at a time; segment, map, label keyframes, fine-tune, swap.

``OnlineLoop.push(frame)`` labels the frame with the live model, integrates every k-th frame
into the semantic map, and on keyframes ray casts the map and refines the pseudo-label with SAM
into a training label. Every N frames a training round (a few optimizer steps on the keyframes
gathered so far) starts on the trainer's own copy of the network, in a background thread, so
``push`` never waits for it; when a round ends its weights are swapped into the live model at
the start of the next ``push``. With ``background=False`` a round runs inside ``push`` instead
(interleaved: slower intake, but the same result on every run).
"""

from __future__ import annotations

import copy
import threading
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from mapsam import labels as nyu40
from mapsam.adaptation.config import OnlineConfig
from mapsam.data.frame import Frame
from mapsam.evaluation import ConfusionMatrix
from mapsam.mapping import MapConfig, SemanticMap
from mapsam.refinement import RefineConfig, refine_image
from mapsam.segmentation.dataset import training_pair
from mapsam.segmentation.inference import Labeler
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

    def line(self) -> str:
        parts = [
            f"frames {self.frames_in}",
            f"map {self.map_blocks} blocks",
            f"keyframes {self.keyframes}",
            f"rounds {self.rounds_done}/{self.rounds_started}",
        ]
        if self.last_loss is not None:
            parts.append(f"loss {self.last_loss:.3f}")
        if self.miou is not None:
            parts.append(f"mIoU {self.miou:.1f}")
        return " | ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Trainer:
    """Owns the training copy of the network and its optimizer across rounds; each step is
    ``fit``'s (:func:`mapsam.segmentation.train.train_step`). The learning rate stays at
    ``lr``: a stream has no known length for a schedule to decay over."""

    def __init__(self, model: nn.Module, cfg: OnlineConfig, device: torch.device) -> None:
        self.model = copy.deepcopy(model).to(device)
        self.cfg = cfg
        self.device = device
        self.optimizer = make_optimizer(self.model, cfg.train)
        self.rounds = 0

    def run_round(self, samples: list[tuple[np.ndarray, np.ndarray]]) -> tuple[dict, float]:
        """``round_steps`` steps on batches drawn from ``samples``; returns weights and loss."""
        cfg = self.cfg
        rng = np.random.default_rng([cfg.train.seed, self.rounds, 3])
        self.rounds += 1
        weights = None
        if cfg.train.loss == "balanced":
            counts = sum(
                np.bincount(lab.ravel(), minlength=nyu40.NUM_CLASSES + 1) for _, lab in samples
            )
            weights = class_weights(counts).to(self.device)
        train_mode(self.model, cfg.train)
        losses = []
        batch = max(2, min(cfg.train.batch_size, len(samples)))

        def forward(x: torch.Tensor) -> torch.Tensor:
            return self.model(x)["out"]

        for _ in range(cfg.round_steps):
            picks = rng.choice(len(samples), batch, replace=len(samples) < batch)
            pairs = [training_pair(*samples[int(i)], cfg.augment, rng) for i in picks]
            x = torch.stack([p[0] for p in pairs]).to(self.device)
            y = torch.stack([p[1] for p in pairs]).to(self.device)
            loss = train_step(forward, self.optimizer, x, y, weights)
            if loss is not None:
                losses.append(loss)
        state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        return state, float(np.mean(losses)) if losses else float("nan")


class OnlineLoop:
    """Streaming adaptation over frames pushed one at a time (see the module)."""

    def __init__(
        self,
        model: nn.Module,
        sam: Any,
        cfg: OnlineConfig | None = None,
        map_cfg: MapConfig | None = None,
        refine_cfg: RefineConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.cfg = (cfg or OnlineConfig()).validate()
        self.device = torch.device(device)
        self.labeler = Labeler(model, self.device, batch_size=1)
        self.sam = sam
        self.refine_cfg = refine_cfg or RefineConfig()
        self.map = SemanticMap(map_cfg, self.device)
        self.buffer: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.cfg.buffer)
        self.trainer = Trainer(model, self.cfg, self.device)
        self.status = OnlineStatus()
        self._confusion = ConfusionMatrix()
        self._thread: threading.Thread | None = None
        self._pending: dict | None = None
        self._lock = threading.Lock()
        self._since_round = 0
        self._error: BaseException | None = None
        if self.cfg.labels == "refined" and sam is None:
            raise ValueError("refined labels need a SAM segmenter (sam=None given)")

    @property
    def model(self) -> nn.Module:
        """The live model (what labels incoming frames)."""
        return self.labeler.model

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
            self._confusion.update(labels, frame.gt)
            st.scored_frames += 1
            st.miou = 100 * self._confusion.miou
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
                self._add_keyframe(frame)
        self._since_round += 1
        if (
            self._since_round >= cfg.train_every
            and len(self.buffer) >= cfg.min_keyframes
            and not self.training
        ):
            self._start_round()
        return labels

    def _add_keyframe(self, frame: Frame) -> None:
        rendered = self.map.render(frame.K_color, frame.pose, frame.color_size)
        target = rendered.label
        if self.cfg.labels == "refined":
            target = refine_image(self.sam, frame.rgb, target, self.refine_cfg).labels
        if target.any():
            self.buffer.append((frame.rgb, target))
            self.status.keyframes += 1

    def _start_round(self) -> None:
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
            self.model.load_state_dict(state)
            self.model.eval()
            self.status.model_swaps += 1

    def close(self) -> OnlineStatus:
        """Wait for a running round and swap its weights in; returns the final status."""
        if self._thread is not None:
            self._thread.join()
        self._swap_in()
        return self.status
