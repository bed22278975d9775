"""Named training presets for `nerf-train scene`: one dataclass, every field documented."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from train.fast import FastConfig
from train.models import NerfConfig
from train.perf import PRECISIONS


@dataclass
class ScenePreset:
    name: str = "course"
    model: NerfConfig | FastConfig = field(default_factory=NerfConfig)
    """The network (the handout's Figure 4 MLP by default)."""
    iterations: int = 3000
    lr: float = 5e-4
    """Adam's learning rate (the fast field: of its grids; see network_lr)."""
    network_lr: float | None = None
    """Fast field: the learning rate of its MLPs, while the grids take `lr` (None: `lr` for
    both). Warm-up and decay scale both alike."""
    n_samples: int = 64
    """Samples per ray, stratified between near and far."""
    render_oversampling: int = 1
    """The trained model is rendered (held-out evaluation, the checkpoint's and the ONNX
    file's n_samples: `nerf-train eval`, the viewer) with n_samples × this samples per ray.
    A field trained on jittered samples is continuous, and the midpoints of its training
    count under-resolve its thin surfaces: ×2 gained 0.18–0.21 dB and 0.002–0.009 SSIM on
    fern, the room and Lego, ×4 and ×8 nothing more (BENCHMARKS.md, "Session 18")."""
    near: float | None = None
    """Near bound; None = the scene's (0.667 for the course data)."""
    far: float | None = None
    """Far bound; None = the scene's (2.0 for the course data)."""
    rays_per_batch: int | None = None
    """None = one whole random training image per iteration (the handout); otherwise a batch
    of this many random rays drawn across all training images."""
    perturb: bool = False
    """Jitter each sample inside its bin while training (evaluation is always unjittered)."""
    eval_every: int = 25
    """Evaluate on the held-out views every this many iterations..."""
    eval_share: float | None = None
    """...skipping an evaluation that would take the evaluating past this share of the run's
    wall time (None: every eval_every iterations, as the handout's curve wants). Held-out
    renders cost more as images grow: at 400 px the fast preset's took half of a 900 s run.
    An explicit --eval-every turns the cap off."""
    precision: str = "fp32"
    """fp32, bf16 autocast for the network's matmuls, or auto: bf16 where the hardware has
    it (AMX / AVX512-BF16, a bf16 GPU), else fp32 (train.perf.resolve_precision)."""
    chunk: int = 2**15
    """Samples per network call (memory bound, not a quality knob)."""
    seed: int = 0
    lr_decay: float = 1.0
    """Final learning rate as a fraction of `lr` (exponential decay); 1 = constant."""
    lr_warmup: int = 0
    """Raise the learning rate linearly from lr / lr_warmup to lr over the first this many
    iterations (0: start at lr). Lets the fast field train at a rate that diverges when its
    first steps take it at once (BENCHMARKS.md, "Session 9")."""
    occupancy_every: int = 16
    """Fast field: re-estimate the occupancy grid every this many iterations..."""
    occupancy_warmup: int = 256
    """...after this many iterations (until then only the visual hull prunes)."""
    occupancy_alpha: float = 0.01
    """A cell stays occupied while σ·δ (δ = (far − near)/n_samples; an unbounded scene's
    in the world at the cell, `train.scene_model.occupancy_threshold`) exceeds this."""
    prune_below: float | None = None
    """Fast field: skip training samples whose transmittance is below this (early ray
    termination found by a density-only pass); None evaluates every occupied sample."""
    background_opacity: float = 0.0
    """Fast field: weight of an L1 penalty on the opacity of rays whose pixel is exactly the
    uniform background (no floaters that only the training views' background hides)."""
    pixel_jitter: bool = False
    """Fast field: send each training ray through a random point of its pixel instead of
    the pixel's centre (instant-ngp). Off: with rays through pixel centres it costs held-out
    PSNR on lego_100 (BENCHMARKS.md, "The pixel-centre fix"); evaluation renders one ray per
    pixel centre, which is what centre rays train for."""
    tv_weight: float = 0.0
    """Fast field: weight of a total-variation penalty on the feature grids (smooths cells
    the training rays leave unconstrained, which novel views would see as noise)."""
    distortion_weight: float = 0.0
    """Fast field: weight of mip-NeRF 360's distortion loss (`train.fast.distortion_loss`):
    compact weights along each ray instead of fog, which real captures settle into otherwise
    (and fog keeps every sample of a ray in the network's work)."""
    tv_cells: int = 2**15
    """Fast field: random cells per grid level that estimate the TV penalty each step."""
    random_background: bool = False
    """Composite every training ray's render and target over a fresh random colour
    (`--background random`; needs RGBA data): the model cannot bake the background colour into
    the object or its surroundings. Evaluation and the viewer use the scene's background."""

    def validate(self) -> None:
        checks = {
            "--iterations": self.iterations >= 1,
            "--lr": self.lr > 0,
            "--samples": self.n_samples >= 1,
            "--eval-every": self.eval_every >= 1,
            "--chunk": self.chunk >= 1,
            "--rays-per-batch": self.rays_per_batch is None or self.rays_per_batch >= 1,
            "--lr-warmup": self.lr_warmup >= 0,
            "--network-lr": self.network_lr is None or self.network_lr > 0,
            "--render-oversampling": self.render_oversampling >= 1,
        }
        for option, ok in checks.items():
            if not ok:
                raise ValueError(f"{option}: impossible value for preset {self.name!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.kind == "fast" and self.rays_per_batch is None:
            raise ValueError(f"--rays-per-batch: preset {self.name!r} trains the fast field, "
                             f"which needs ray batches (whole images are the MLP's recipe)")
        if self.kind != "fast" and self.network_lr is not None:
            raise ValueError(f"--network-lr: preset {self.name!r} trains one MLP; only the "
                             f"fast field has grids and networks to give separate rates")
        if self.near is not None and self.far is not None and not 0 <= self.near < self.far:
            raise ValueError(f"--near/--far: need 0 <= near < far, got {self.near}, {self.far}")

    @property
    def render_samples(self) -> int:
        """Samples per ray of the rendered model (`render_oversampling`)."""
        return self.n_samples * self.render_oversampling

    @property
    def kind(self) -> str:
        """The checkpoint kind this preset trains: "fast" (the grid field) or "nerf" (the MLP)."""
        return "fast" if isinstance(self.model, FastConfig) else "nerf"

    def replace(self, **changes) -> "ScenePreset":
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


PRESETS: dict[str, ScenePreset] = {
    # The handout: Lx=10, Ld=4, lr 5e-4, 3000 iterations, 64 samples, near 0.667, far 2, one
    # random whole training image per iteration, evaluation every 25 iterations; but seed 1:
    # with the handout's seed 0 the recipe collapses (every σ < 0 by iteration 20, an all-black
    # model, BENCHMARKS.md). `--seed 0` is the handout verbatim; the loop stops a collapse.
    "course": ScenePreset(name="course", seed=1),
    # The CPU recipe: multiresolution dense grids + tiny MLPs (train/fast.py), 1024 random rays
    # per step across all images, 128 jittered samples of which only those in occupied cells
    # (visual hull ∧ density) reach the network. Meant to be run with --time-budget: in a fixed
    # time, 1024 rays a step beat 4096, 2048 and 512 on the official test views (BENCHMARKS.md,
    # "Session 8"): more, cheaper Adam steps until the per-step overhead dominates. The grids
    # learn at 0.16 and the MLPs at 5e-3 (DVGO's split: +1.0 dB over one rate of 2e-2 there,
    # session 10), both decaying to 0.1× after a 100-step warm-up (session 9: without it the
    # first steps over a white background can turn every colour black for good).
    "fast": ScenePreset(name="fast", model=FastConfig(), iterations=20_000, lr=0.16,
                        network_lr=5e-3, n_samples=128, rays_per_batch=1024, perturb=True,
                        eval_every=500, lr_decay=0.1, lr_warmup=100, precision="auto",
                        prune_below=1e-3, eval_share=0.1, render_oversampling=2),
}


SCENE_MODEL_CHANGES: dict[tuple[str, str], dict] = {
    # Forward-facing captures in NDC (t ∈ [0, 1] linear in disparity): 64 samples beat 128 in
    # a fixed time (each step is cheaper, and a sample step already spans a fine depth at the
    # near end); the distortion loss turns the fog such scenes start as into surfaces, which
    # the occupancy grid (refreshed from step 64: no visual hull prunes these scenes) and
    # early termination then skip. A TV penalty (0.01) helped alone but, with it, cost a
    # quarter of the steps (its dense gradients) and 0.5 dB at 300 s (BENCHMARKS.md,
    # "Session 12").
    ("fast", "forward"): {"n_samples": 64, "distortion_weight": 0.002, "occupancy_warmup": 64},
    # Captures all around, contracted (export/format/scene_model.py): the preset's 128 samples
    # (half in the unit region, half for the room out to infinity), the same distortion loss
    # and early occupancy as forward scenes (no visual hull prunes them either).
    ("fast", "unbounded"): {"distortion_weight": 0.002, "occupancy_warmup": 64},
}
"""Preset fields that a scene model changes, per (preset, scene model kind), unless the
command line sets them (`for_scene_model`)."""


def for_scene_model(preset: ScenePreset, kind: str, given: set[str] = frozenset()
                    ) -> tuple[ScenePreset, dict]:
    """(preset with SCENE_MODEL_CHANGES of (preset.name, kind) applied to the fields not in
    `given`, the changes made: field -> value)."""
    changes = {field: value for field, value in
               SCENE_MODEL_CHANGES.get((preset.name, kind), {}).items() if field not in given}
    return dataclasses.replace(preset, **changes), changes


def get_preset(name: str) -> ScenePreset:
    if name not in PRESETS:
        raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {name!r}")
    return dataclasses.replace(PRESETS[name])
