"""Shared training configuration; `stage1.py`, `stage2.py`, `stage3.py` specialise it.

Every value a user may change lives here and is overridable from the command line
(`--config.optimizer.lr.llm=3e-5`). Variants (`:pi0`, `:small`, `:tiny`) pick the model size and
the matching batch/length defaults; the paper's recipe (appendix, "Detailed configuration for
each training stage") is the `pi0` default.
"""

from __future__ import annotations

import ml_collections

VARIANTS = ("pi0", "small", "mini", "tiny")
# Variants trained from random initialisation (no pretrained checkpoint exists for their sizes).
FROM_SCRATCH = ("small", "mini", "tiny")
# Optimiser groups: which parameters each learning rate applies to (see train/optimizer.py).
GROUPS = ("vision", "llm", "expert")


def get_base_config(variant: str) -> ml_collections.ConfigDict:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
    c = ml_collections.ConfigDict()
    c.variant = variant
    c.stage = 3
    c.seed = 0
    c.num_train_steps = {"pi0": 1000, "small": 2000, "mini": 3000, "tiny": 400}[variant]
    c.num_epochs = 0  # > 0: derive num_train_steps from the dataset size (stage 3 uses 20)
    c.init_from = ""  # params-only export of the previous stage (or an imported pi0 checkpoint)
    c.tokenizer = ""  # SentencePiece model file; empty: the built-in tokenizer
    c.tokenizer_preset = "auto"  # "paligemma": gate tokens on ids 257020-257022 (PALIGEMMA_SPECIAL)
    # N > 0: each integer 0..N-1 (pixel coordinates) is one token, after the tokenizer's pieces (new
    # embedding rows; an `init_from` export with fewer rows gets freshly initialised ones)
    c.tokenizer_numbers = 0

    c.model = ml_collections.ConfigDict()
    c.model.variant = variant  # sketcher_jax.models.VARIANTS
    c.model.dtype = "bfloat16" if variant in ("pi0", "small") else "float32"
    c.model.param_dtype = "float32"
    c.model.remat = "full" if variant == "pi0" else "none"
    c.model.attention = "auto"
    # True: the flow-matching loss trains only the action expert (it reads the backbone's keys and values
    # as constants), so acting does not overwrite what the reasoning stages taught the backbone
    c.model.knowledge_insulation = False
    c.model.num_images = 3  # base view, wrist view, sketch image

    c.data = ml_collections.ConfigDict()
    c.data.path = ""  # empty: the built-in MJX suite, generated into `cache_dir` on first use
    c.data.cache_dir = "~/.cache/sketcher_jax/datasets"
    c.data.tasks = ("stack_blocks", "place_a2b_left", "place_a2b_right")
    c.data.episodes_per_task = {"pi0": 200, "small": 200, "mini": 200, "tiny": 8}[variant]
    # Total sequence (images + text + action tokens); small / mini: 3 x 64 image tokens + the reasoning;
    # tiny: 3 x 16 image tokens + 347 text tokens, room for the MJX suite's longest reasoning sample
    # (a quickstart update is 15-20 % faster than at 448 on a CPU).
    c.data.max_len = {"pi0": 1280, "small": 640, "mini": 640, "tiny": 400}[variant]
    c.data.num_workers = 0
    c.data.episode_cache = 256  # decoded episodes kept per process (samples are drawn across episodes)
    c.data.mode_balanced = True  # False: reasoning and action samples in their natural proportions
    c.data.reasoning_share = 0.5  # share of reasoning samples when mode-balanced (0.5 = eq. 1)
    # > 0: every stage-3 micro-batch comes as a reasoning part (reasoning_share of it) and an action part
    # of only this many text tokens (prompt + gate; the rest of max_len is padding sized for the
    # reasoning), one update over both. 0: mixed batches, full length.
    c.data.action_text_len = 0
    # Stage 3, with action_text_len > 0: this share of the reasoning part replays the stage-1 corpus of the
    # same episodes, so the grounding stage 1 taught keeps being trained (stage 3 alone overwrote it on
    # the GPU: sketch boxes at IoU 0.07 after stage-1 answers at 0.76, RESULTS session 22)
    c.data.replay_share = 0.0
    c.data.corpora = ()  # stage 1: extra corpus dirs or LLaVA .json/.jsonl files (images relative to it)
    # What the policy sees and predicts (sketcher_jax.data.transforms; stored with the export).
    c.data.state_dims = 6  # leading proprio dims fed to the model (x, y, z, yaw, fingers; no velocities)
    c.data.delta_action_dims = 4  # x, y, z, yaw targets relative to the current pose (gripper absolute)
    c.data.sketch_state = False  # the sketch's grasp point and goal also in the state's last 6 dims
    # Ablation rows (train.experiment): what the training targets and renders contain.
    c.data.sketch_primitives = ()  # empty: all; else the kept subset of ("box", "keypoint", "arrow")
    c.data.spatial_reasoning = True  # False: the sketch JSON follows the temporal reasoning directly
    c.data.sketch_image = True  # False: the sketch image slot is masked (w/o Visual Sketch)
    c.data.reasoning = True  # False: pi0-style baseline (action samples only: no subtask, no sketch)
    c.data.task_level_sketch = False  # True: every subtask acts on the episode's first sketch

    c.batch_size = {"pi0": 32, "small": 32, "mini": 16, "tiny": 8}[variant]  # global batch
    c.grad_accumulation = {"pi0": 2, "small": 1, "mini": 1, "tiny": 1}[variant]

    c.optimizer = ml_collections.ConfigDict()
    if variant in FROM_SCRATCH:
        # Random init: every tower trains, at from-scratch learning rates, warmup then cosine decay.
        lr = {"small": 3e-4, "mini": 1e-3, "tiny": 1e-3}[variant]
        c.optimizer.lr = ml_collections.ConfigDict({"vision": lr, "llm": lr, "expert": lr})
        c.optimizer.frozen = ()
        c.optimizer.schedule = "cosine"
    else:
        # The paper's fine-tuning recipe, for pretrained weights (`init_from`): ViT frozen, LLM 1e-5,
        # expert 1e-4, constant after warmup.
        c.optimizer.lr = ml_collections.ConfigDict({"vision": 1e-6, "llm": 1e-5, "expert": 1e-4})
        c.optimizer.frozen = ("vision",)  # groups that get no update and no optimiser state
        c.optimizer.schedule = "constant"  # "constant" (with warmup) or "cosine"
    c.optimizer.warmup_fraction = 0.05
    c.optimizer.weight_decay = 0.05
    c.optimizer.b1 = 0.9
    c.optimizer.b2 = 0.95
    c.optimizer.clip_norm = 1.0
    c.optimizer.ema_decay = 0.0  # > 0 keeps an EMA of the params (exported instead of the raw ones)

    c.loss = ml_collections.ConfigDict({"text": 1.0, "action": 1.0})

    c.augment = ml_collections.ConfigDict()
    c.augment.perturb = True  # stage-3 sketch perturbation inside the jitted step
    c.augment.min_iou = 0.8
    c.augment.point_radius = 5.0

    c.mesh = ml_collections.ConfigDict({"data": -1, "fsdp": 1, "tensor": 1})

    c.log_every = 10
    c.checkpoint_every = 200
    c.keep_checkpoints = 3
    c.tensorboard = True  # TensorBoard events under <workdir>/tensorboard (besides metrics.jsonl)
    c.eval_every = 0  # > 0: closed-loop MJX evaluation of the live params every N steps (and at the end)
    c.eval_num_envs = 16  # envs per task
    c.eval_tasks = ()  # empty: data.tasks
    c.eval_max_steps = 0  # control steps per episode; 0: each task's default
    return c


def reasoning_only(
    c: ml_collections.ConfigDict, *, vision_lr: float, llm_lr: float
) -> ml_collections.ConfigDict:
    """Stages 1 and 2: text targets only (no action loss, expert frozen, no sketch augmentation),
    cosine schedule with 3 % warmup."""
    c.data.mode_balanced = False
    if c.variant not in FROM_SCRATCH:  # from-scratch variants keep their from-scratch rates
        c.optimizer.lr.vision, c.optimizer.lr.llm = vision_lr, llm_lr
    c.optimizer.frozen = ("expert",)
    c.optimizer.schedule = "cosine"
    c.optimizer.warmup_fraction = 0.03
    c.loss.action = 0.0
    c.augment.perturb = False
    return c
