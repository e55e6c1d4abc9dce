#!/usr/bin/env python3
"""Time the official VPDD code (github.com/tinnerhrhe/VPDD) at its Meta-World
configuration, with random weights and random inputs, for comparison with
`vpdd bench denoisers --presets paper` (scripts/bench_official.sh runs both,
interleaved, and prints the table).

What is measured, each in a fresh subprocess so that each peak RSS is its own:

  reverse-step-b1   one reverse denoising step at batch 1, as
                    GaussianVideoDiffusion.sample_mask takes each of its steps:
                    p_θ1 (pretrainModel, the Perceiver) and p_θ2
                    (MetaFinetuneModel_v1, the GPT-2) forwards, the truncation,
                    the posterior and the Gumbel draw
  pretrain-step-2   a pre-training step (GaussianVideoDiffusion.loss, backward,
                    Adam step) on 2 sequences: one MetaDataset item, a robot
                    clip and a human clip
  pretrain-step-4   the same on 4 sequences (two items)
  finetune-step-4   a fine-tuning step (pretrain=False: p_θ1 frozen, p_θ2
                    trained) on 4 sequences; a MetaFinetuneDataset item holds
                    one sequence per task (50), here 4

Each is run once to warm up, then timed --repeats times; the median is
reported (the upper median, as vpdd's bench takes it). Peak RSS is the child
process's ru_maxrss as wait4 reports it, which is what /usr/bin/time -v reports
for vpdd; the child's own VmHWM is recorded beside it.

Like vpdd's bench, a training step here is one forward/backward of the given
sequences and one optimizer step: the official MetaworldTrainer accumulates
gradient_accumulate_every = 2 such batches per optimizer step and keeps an EMA
copy updated every 10 steps; neither is timed (vpdd's bench times neither).

The official code imports much more than the measured path uses (gym, d4rl,
Meta-World, CLIP and TensorBoard through diffuser/utils/; timm, Transformer-XL,
PyTorch Lightning, torchvision and h5py through video_model.py and videogpt/).
This script therefore loads only the files that define the measured classes,
by path: diffuser/models/{video_model,diffusion,helpers,utils,GPT2}.py and
videogpt/{vqvae,utils,attention}.py, without running the package __init__
files (diffuser/models/__init__.py imports every model of the repository).
Where one of those files imports a module that is missing or broken here and
whose names the measured path never calls, a stand-in module takes its place;
every stand-in is listed in the JSON (`stand_ins`) and on stderr, and
--strict refuses them. The networks, the diffusion class and their
arguments are the official ones.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

# --------------------------------------------------------------------------
# The official Meta-World configuration.
#
# scripts/pretrain_meta.py builds the model and the diffusion from these
# (its model_config and diffusion_config); its args.* come from
# config/locomotion.py (base['diffusion']) and the README's commands:
#   pre-training: --model models.VideoDiffuserModel --diffusion models.GaussianVideoDiffusion
#                 --loss_type video --batch_size 10 --loader datasets.MetaDataset --act_classes 48
#   fine-tuning:  the same with --loader datasets.MetaFinetuneDataset --pretrain False --batch_size 1
# --------------------------------------------------------------------------

HORIZON = 1  # config/locomotion.py: 'horizon': 1 (the diffusion and model make it 4*horizon action rows)
N_DIFFUSION_STEPS = 100  # config/locomotion.py: 'n_diffusion_steps': 100
LEARNING_RATE = 2e-4  # config/locomotion.py: 'learning_rate': 2e-4 (MetaworldTrainer's Adam)
OBS_CLASSES = 2048  # pretrain_meta.py: obs_cls=2048, obs_classes=2048 (the VQ-VAE's codebook)
ACTION_DIM = 4  # pretrain_meta.py: action_dim=4
CLIP_SIDE = 24  # a 4-frame 96×96 clip is 1×24×24 codes (pretrain_meta.py: observation_dim=24*24)
OBS_LENGTH = CLIP_SIDE * CLIP_SIDE
LANGUAGE_DIM = 1024  # CLIP RN50 text features (pretrainModel.prompt_embed starts with LayerNorm(1024))
GRIPPER_VALUES = 10  # MetaFinetuneDataset.disc_gripper: an index into 10 gripper values
# The README's pre-training command passes --act_classes 48 and MetaFinetuneDataset
# bins the translations into 48 (QuantileDiscretizer(..., 48)); its fine-tuning
# command passes none, which would leave config/locomotion.py's 'act_classes': 256.
DEFAULT_ACT_CLASSES = 48

# vpdd sets these with mallopt at start-up (crates/cli/src/main.rs, tune_allocator):
# page faults are very expensive on small VMs (docs/ARCHITECTURE.md, "The allocator").
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 << 20), "MALLOC_TRIM_THRESHOLD_": str(2**31 - 1)}

# What must be in the checkout, and what each file is needed for.
EXPECTED_FILES = {
    "diffuser/models/video_model.py": "VideoDiffuserModel, pretrainModel (p_θ1) and MetaFinetuneModel_v1 (p_θ2)",
    "diffuser/models/diffusion.py": "GaussianVideoDiffusion (loss, sample_mask, p_sample)",
    "diffuser/models/helpers.py": "SinusoidalPosEmb, imported by video_model.py and diffusion.py",
    "diffuser/models/utils.py": "PreNorm, PerAttention, FeedForward, CrossAttention (the Perceiver's layers)",
    "diffuser/models/GPT2.py": "GPT2Model, p_θ2's transformer (MetaFinetuneModel_v1 imports it from .GPT2)",
    "videogpt/vqvae.py": "VQVAE and Codebook.dictionary_lookup (p_θ1 embeds codes through it)",
    "videogpt/utils.py": "shift_dim, imported by video_model.py",
    "videogpt/attention.py": "MultiHeadAttention, the VQ-VAE's axial attention",
    "scripts/pretrain_meta.py": "the Meta-World training script this configuration is read from",
    "config/locomotion.py": "the defaults of the training script's arguments",
}
MISSING_FILE_HINTS = {
    "diffuser/models/GPT2.py": (
        "some copies of the repository hold only diffuser/models/__pycache__/GPT2.cpython-38.pyc; "
        "MTDiff (github.com/tinnerhrhe/MTDiff), which the README names as VPDD's base, has "
        "diffuser/models/GPT2.py"
    ),
}


class Measurement:
    def __init__(self, what, sequences, pretrain, timer):
        self.what, self.sequences, self.pretrain, self.timer = what, sequences, pretrain, timer


def measurements():
    """The measurements by name (a function, so that --help imports no torch)."""
    return {
        "reverse-step-b1": Measurement(
            "one reverse step, batch 1 (both networks + bookkeeping)", 1, False, time_reverse_steps
        ),
        "pretrain-step-2": Measurement("pre-training step, 2 sequences", 2, True, time_pretraining_steps),
        "pretrain-step-4": Measurement("pre-training step, 4 sequences", 4, True, time_pretraining_steps),
        "finetune-step-4": Measurement("fine-tuning step, 4 sequences", 4, False, time_finetuning_steps),
    }


class LayoutError(Exception):
    """The checkout is missing, or laid out otherwise than this script expects."""


# --------------------------------------------------------------------------
# The checkout
# --------------------------------------------------------------------------


def check_checkout_layout(checkout):
    """Refuses a checkout that lacks a file the measured classes live in."""
    if not checkout.is_dir():
        raise LayoutError(
            f"{checkout} is not a directory: --official must name a checkout of github.com/tinnerhrhe/VPDD"
        )
    missing = [rel for rel in EXPECTED_FILES if not (checkout / rel).is_file()]
    if missing:
        lines = []
        for rel in missing:
            hint = MISSING_FILE_HINTS.get(rel)
            lines.append(f"  {rel}: expected to hold {EXPECTED_FILES[rel]}" + (f" ({hint})" if hint else ""))
        raise LayoutError(
            f"{checkout} does not look like a checkout of github.com/tinnerhrhe/VPDD; missing:\n" + "\n".join(lines)
        )


def configuration_differences(checkout):
    """Where the checkout's Meta-World configuration differs from the constants above.

    A plain reading of the source text, so that a checkout that changed a value
    is reported, not measured silently with this script's copy."""
    expected = {
        "config/locomotion.py": [
            (r"'horizon':\s*1,", "'horizon': 1"),
            (r"'n_diffusion_steps':\s*100,", "'n_diffusion_steps': 100"),
            (r"'learning_rate':\s*2e-4,", "'learning_rate': 2e-4"),
            (r"'gradient_accumulate_every':\s*2,", "'gradient_accumulate_every': 2"),
        ],
        "scripts/pretrain_meta.py": [
            (r"transition_dim=24\b", "transition_dim=24"),
            (r"obs_cls=2048\b", "obs_cls=2048"),
            (r"cond_dim=512\b", "cond_dim=512"),
            (r"num_tasks=50\b", "num_tasks=50"),
            (r"action_dim=4\b", "action_dim=4"),
            (r"meta=True\b", "meta=True"),
            (r"observation_dim=24\*24\b", "observation_dim=24*24"),
            (r"obs_classes=2048\b", "obs_classes=2048"),
            (r"utils\.MetaworldTrainer\b", "trainer utils.MetaworldTrainer"),
        ],
    }
    differences = []
    for rel, patterns in expected.items():
        text = (checkout / rel).read_text(encoding="utf-8", errors="replace")
        differences += [f"{rel}: no `{shown}`" for pattern, shown in patterns if not re.search(pattern, text)]
    return differences


def git_commit(checkout):
    try:
        out = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
        return out.stdout.strip() or None
    except OSError:
        return None


# --------------------------------------------------------------------------
# Loading the official code
# --------------------------------------------------------------------------


class StandIns:
    """Stand-in modules for imports the measured path never calls, each recorded."""

    def __init__(self, strict):
        self.strict = strict
        self.used = []

    def refuse_or_record(self, module, reason):
        if self.strict:
            raise LayoutError(f"--strict: {reason}")
        self.used.append({"module": module, "reason": reason})
        print(f"bench_official: stand-in for {module}: {reason}", file=sys.stderr)

    def for_unimportable(self, module, attributes, why_unused):
        """`module` as it is if it imports, else a stand-in offering `attributes`."""
        import importlib

        try:
            importlib.import_module(module)
            return
        except Exception as e:  # a broken install is as unusable as a missing one
            error = f"{type(e).__name__}: {e}"
        self.refuse_or_record(module, f"`import {module}` failed ({error}); {why_unused}")
        top = module.split(".")[0]
        for name in [n for n in sys.modules if n == top or n.startswith(top + ".")]:
            del sys.modules[name]
        parts = module.split(".")
        parent = None
        for i in range(len(parts)):
            name = ".".join(parts[: i + 1])
            stand_in = types.ModuleType(name, f"bench_official.py's stand-in for {name}")
            stand_in.__path__ = []
            sys.modules[name] = stand_in
            if parent is not None:
                setattr(parent, parts[i], stand_in)
            parent = stand_in
        for name, value in attributes.items():
            setattr(parent, name, value)


def never_called(module, name):
    """A class that says so if the measured path does instantiate it after all."""

    def refuse(*args, **kwargs):
        raise RuntimeError(
            f"{module}.{name} is bench_official.py's stand-in, yet the measured path called it: "
            "the official code differs from what this script expects"
        )

    return type(name, (), {"__init__": refuse, "__call__": refuse})


def refuse_attribute(module):
    """A module __getattr__ that says so if the measured path reads a name of a stand-in module."""

    def refuse(name):
        if name.startswith("__"):
            raise AttributeError(name)  # what import machinery and inspect probe for
        never_called(module, name)()

    return refuse


def lightning_stand_in():
    """pl.LightningModule without Lightning: VQVAE.__init__ calls only save_hyperparameters();
    its layers are plain torch.nn, so the VQ-VAE built on this is the official one."""
    import torch

    class LightningModule(torch.nn.Module):
        def save_hyperparameters(self, *args, **kwargs):
            pass

    return {
        "LightningModule": LightningModule,
        "LightningDataModule": never_called("pytorch_lightning", "LightningDataModule"),
    }


def load_checkout_videogpt(checkout, stand_ins):
    """The checkout's videogpt package: VQVAE, with its modified Codebook.dictionary_lookup
    (513 zero rows past the 2048 codes, so that the mask token, 2048 + act_classes, embeds as zeros),
    and shift_dim."""
    import importlib

    folder = (checkout / "videogpt").resolve()
    try:
        package = importlib.import_module("videogpt")
        origin = getattr(package, "__file__", None)
        if origin and Path(origin).resolve().is_relative_to(folder) and hasattr(package, "VQVAE"):
            importlib.import_module("videogpt.utils")
            return package
        reason = f"`import videogpt` found {origin or 'a namespace package'}, not {folder}/__init__.py"
    except Exception as e:
        reason = f"`import videogpt` failed ({type(e).__name__}: {e})"
    stand_ins.refuse_or_record(
        "videogpt",
        reason + "; loaded videogpt/vqvae.py, utils.py and attention.py from the checkout instead, with "
        "stand-ins for VideoData, VideoGPT and load_videogpt (video_model.py imports them, the measured path "
        "calls none)",
    )
    for name in [n for n in sys.modules if n == "videogpt" or n.startswith("videogpt.")]:
        del sys.modules[name]
    package = types.ModuleType("videogpt", "the checkout's videogpt/, without its __init__.py")
    package.__path__ = [str(folder)]
    sys.modules["videogpt"] = package
    vqvae = importlib.import_module("videogpt.vqvae")  # pulls in .utils and .attention
    package.utils = importlib.import_module("videogpt.utils")
    package.VQVAE = vqvae.VQVAE
    for name in ("VideoData", "VideoGPT", "load_videogpt"):
        setattr(package, name, never_called("videogpt", name))
    return package


def provide_transfo_xl_names(stand_ins):
    """video_model.py imports TransfoXLModel and TransfoXLConfig, which it never uses;
    recent transformers releases dropped them."""
    import transformers

    try:
        from transformers import TransfoXLConfig, TransfoXLModel  # noqa: F401

        return
    except Exception as e:
        error = f"{type(e).__name__}: {e}"
    stand_ins.refuse_or_record(
        "transformers.TransfoXLModel, transformers.TransfoXLConfig",
        f"not importable ({error}); video_model.py imports them and uses neither",
    )
    for name in ("TransfoXLModel", "TransfoXLConfig"):
        setattr(transformers, name, never_called("transformers", name))


def import_official_module(module, rel):
    import importlib

    try:
        return importlib.import_module(module)
    except LayoutError:
        raise
    except Exception as e:
        hint = ""
        if "transformers" in str(e) or "Conv1D" in str(e) or "model_parallel_utils" in str(e):
            hint = (
                " (the official diffuser/models/GPT2.py is a copy of an old transformers GPT-2: it needs a "
                "transformers 4.x that still has transformers.file_utils, transformers.modeling_utils.Conv1D, "
                "SequenceSummary, find_pruneable_heads_and_indices, prune_conv1d_layer and "
                "transformers.utils.model_parallel_utils)"
            )
        raise LayoutError(f"importing the official {rel} failed: {type(e).__name__}: {e}{hint}") from e


def load_official_code(checkout, strict):
    """The official classes the measurements use, and the stand-ins it took."""
    import inspect

    for required, why in (
        ("torch", "the official code is PyTorch"),
        ("einops", "the official models rearrange with einops (pip install einops)"),
        ("transformers", "p_θ2 is built from transformers.GPT2Config (pip install 'transformers<5')"),
    ):
        try:
            __import__(required)
        except Exception as e:
            raise LayoutError(f"`import {required}` failed ({type(e).__name__}: {e}): {why}") from e

    stand_ins = StandIns(strict)
    sys.path.insert(0, str(checkout))
    stand_ins.for_unimportable(
        "pytorch_lightning",
        lightning_stand_in(),
        "the VQ-VAE's base class; VQVAE.__init__ calls only save_hyperparameters() of it",
    )
    stand_ins.for_unimportable(
        "skvideo.io",
        {"vwrite": never_called("skvideo.io", "vwrite")},
        "videogpt/utils.py imports it for save_video_grid only",
    )
    stand_ins.for_unimportable(
        "timm.models.vision_transformer",
        {name: never_called("timm.models.vision_transformer", name) for name in ("PatchEmbed", "Attention", "Mlp")},
        "video_model.py imports PatchEmbed, Attention and Mlp; the measured classes use none (Mlp is redefined "
        "in the file)",
    )
    videogpt = load_checkout_videogpt(checkout, stand_ins)
    provide_transfo_xl_names(stand_ins)

    # The diffuser and diffuser.models packages, without their __init__ files.
    for name, folder in (("diffuser", checkout / "diffuser"), ("diffuser.models", checkout / "diffuser" / "models")):
        package = types.ModuleType(name, f"the checkout's {folder}, without its __init__.py")
        package.__path__ = [str(folder)]
        sys.modules[name] = package
    sys.modules["diffuser"].models = sys.modules["diffuser.models"]
    if strict:
        sys.modules["diffuser"].utils = import_official_module("diffuser.utils", "diffuser/utils/__init__.py")
    else:
        # diffusion.py and helpers.py `import diffuser.utils as utils`; GaussianVideoDiffusion
        # and the models never touch it (only other classes' samplers and losses do).
        utils = types.ModuleType("diffuser.utils", "bench_official.py's stand-in for diffuser.utils")
        utils.__getattr__ = refuse_attribute("diffuser.utils")
        sys.modules["diffuser.utils"] = utils
        sys.modules["diffuser"].utils = utils
        stand_ins.refuse_or_record(
            "diffuser.utils",
            "its __init__ imports gym, d4rl, Meta-World, CLIP and TensorBoard (training.py); diffusion.py and "
            "helpers.py import it, and the measured classes call nothing of it",
        )
    video_model = import_official_module("diffuser.models.video_model", "diffuser/models/video_model.py")
    diffusion = import_official_module("diffuser.models.diffusion", "diffuser/models/diffusion.py")

    for module, rel, names in (
        (video_model, "diffuser/models/video_model.py", ("VideoDiffuserModel", "pretrainModel",
                                                          "MetaFinetuneModel_v1")),
        (diffusion, "diffuser/models/diffusion.py", ("GaussianVideoDiffusion",)),
        (videogpt, "videogpt/vqvae.py", ("VQVAE",)),
    ):
        for name in names:
            if not hasattr(module, name):
                raise LayoutError(f"{rel} defines no {name}: the checkout differs from what this script expects")
    gvd = diffusion.GaussianVideoDiffusion
    for method in ("loss", "p_sample", "predict_start", "predict_start_with_truncation", "sample_mask"):
        if not hasattr(gvd, method):
            raise LayoutError(f"diffuser/models/diffusion.py: GaussianVideoDiffusion has no {method}()")
    if "meta" not in inspect.signature(video_model.VideoDiffuserModel.__init__).parameters:
        raise LayoutError("diffuser/models/video_model.py: VideoDiffuserModel takes no `meta` argument")

    return types.SimpleNamespace(
        VideoDiffuserModel=video_model.VideoDiffuserModel,
        GaussianVideoDiffusion=gvd,
        VQVAE=videogpt.VQVAE,
        truncation=sampler_truncation(gvd),
        stand_ins=stand_ins.used,
    )


def sampler_truncation(gvd):
    """The truncation sample_mask applies ("top0.88r"), read from its source, since
    time_reverse_steps copies that method's set-up."""
    import inspect

    source = inspect.getsource(gvd.sample_mask)
    found = re.search(r"sample_type\s*=\s*[\"'](top[0-9.]+r)[\"']", source)
    if not found or "self.predict_start_ = self.predict_start_with_truncation" not in source:
        raise LayoutError(
            "diffuser/models/diffusion.py: GaussianVideoDiffusion.sample_mask no longer sets "
            "sample_type = \"top…r\" and self.predict_start_ as this script expects"
        )
    return found.group(1)


# --------------------------------------------------------------------------
# The official networks, as the Meta-World training builds them
# --------------------------------------------------------------------------


def vqvae_arguments():
    """VQVAE.add_model_specific_args' defaults (videogpt/vqvae.py) with
    scripts/train_vqvae.py's --n_codes 2048 and the README's --resolution 96;
    a Meta-World clip is 4 frames (pretrain_meta.py: sequence_length = 4)."""
    return argparse.Namespace(
        embedding_dim=256, n_codes=OBS_CLASSES, n_hiddens=256, n_res_layers=6, downsample=(4, 4, 4),
        sequence_length=4, resolution=96,
    )


def model_arguments(act_classes, pretrain, vqvae):
    """VideoDiffuserModel's arguments as pretrain_meta.py's model_config passes them
    (device, verbose and savepath are utils.Config's own: it moves the model to the
    device, and here the device is the CPU)."""
    return dict(
        horizon=HORIZON, transition_dim=24, obs_cls=OBS_CLASSES, act_cls=act_classes, cond_dim=512,
        num_tasks=50, dim_mults=(1, 2, 4, 8), attention=False, train_device="cpu", action_dim=ACTION_DIM,
        vqvae=vqvae, pretrain=pretrain, meta=True,
    )


def diffusion_arguments(act_classes, pretrain):
    """GaussianVideoDiffusion's arguments as pretrain_meta.py's diffusion_config passes them."""
    return dict(
        horizon=HORIZON, observation_dim=OBS_LENGTH, obs_classes=OBS_CLASSES, act_classes=act_classes,
        action_dim=ACTION_DIM, n_timesteps=N_DIFFUSION_STEPS, loss_type="video", clip_denoised=False,
        predict_epsilon=False, action_weight=10, loss_weights=None, loss_discount=1, pretrain=pretrain,
        focal=False, force=False,
    )


def build_official_diffusion(official, act_classes, pretrain):
    """The official GaussianVideoDiffusion over VideoDiffuserModel, random weights.

    As in training, the VQ-VAE is in eval mode (MetaDataset.load_vqvae) and a
    submodule of p_θ1 (pretrainModel keeps self.vqvae); the rest is left in the
    mode construction leaves it (training; VideoDiffuserModel(pretrain=False)
    puts p_θ1 in eval), since neither MetaworldTrainer nor
    scripts/test_finetune_meta.py changes it."""
    vqvae = official.VQVAE(vqvae_arguments()).eval()
    model = official.VideoDiffuserModel(**model_arguments(act_classes, pretrain, vqvae))
    return official.GaussianVideoDiffusion(model, **diffusion_arguments(act_classes, pretrain))


def parameters_without_vqvae(module):
    return sum(p.numel() for name, p in module.named_parameters() if ".vqvae." not in f".{name}")


def official_shape(diffusion):
    """The built networks' sizes, for the report to be checked against vpdd's `paper`
    (read, not relied on: a checkout that names its layers otherwise gets the error here)."""
    try:
        return read_official_shape(diffusion)
    except Exception as e:
        return {"error": f"{type(e).__name__}: {e}"}


def read_official_shape(diffusion):
    model = diffusion.model
    p1 = model.traj_model
    attention, feed_forward = p1.layers[0][0].fn, p1.layers[0][1].fn  # PreNorm(PerAttention), PreNorm(FeedForward)
    shape = {
        "diffusion": {
            "class": type(diffusion).__name__, "timesteps": diffusion.n_timesteps,
            "classes": diffusion.num_classes, "video_tokens": diffusion.obs_length,
            "action_tokens": diffusion.horizon * diffusion.action_dim, "pretrain": diffusion.pretrain,
        },
        "p_theta1": {
            "class": type(p1).__name__, "latents": tuple(p1.latents.shape)[0], "width": tuple(p1.latents.shape)[1],
            "self_attention_blocks": len(p1.layers), "inputs": 2 + 2 * OBS_LENGTH,
            "heads": attention.heads, "head_dim": attention.to_q.out_features // attention.heads,
            # (in, out) of each of the feed-forward's linear layers
            "feed_forward": [tuple(layer.weight.shape)[::-1] for layer in feed_forward.net if hasattr(layer, "weight")],
            "parameters": parameters_without_vqvae(p1),
        },
        "vqvae_parameters": sum(p.numel() for p in p1.vqvae.parameters()),
    }
    p2 = getattr(model, "act_model", None)
    if p2 is not None:
        config = p2.transformer.config
        shape["p_theta2"] = {
            "class": type(p2).__name__, "layers": config.n_layer, "width": config.n_embd, "heads": config.n_head,
            "inner": config.n_inner, "activation": config.activation_function,
            "parameters": parameters_without_vqvae(p2),
        }
    return shape


# --------------------------------------------------------------------------
# Random inputs, shaped as the official datasets and evaluation give them
# --------------------------------------------------------------------------


def pretraining_batch(sequences):
    """A batch of MetaDataset items: each holds 2 sequences (a robot clip and a
    human clip), obs and history [2, horizon, 1, 24, 24] of codes, task [2, 1024],
    value [1]; the DataLoader stacks items on a first axis."""
    import torch

    if sequences % 2:
        raise ValueError("a MetaDataset item holds 2 sequences: pre-training takes an even number")
    items = sequences // 2
    codes = lambda: torch.randint(0, OBS_CLASSES, (items, 2, HORIZON, 1, CLIP_SIDE, CLIP_SIDE))
    x = {"obs": codes().float()}  # np.float32 in MetaDataset.__getitem__
    history = codes().double()  # np.zeros(...) is float64 there
    task = torch.randn(items, 2, LANGUAGE_DIM)
    value = torch.ones(items, 1, dtype=torch.long)
    return x, history, task, value


def finetuning_batch(sequences, act_classes):
    """One MetaFinetuneDataset item of `sequences` sequences (the dataset's holds
    50, one per task): obs and history [S, horizon, 1, 24, 24], act [S, 4, 4] of
    bins (3 translations in [0, act_classes), a gripper index in [0, 10)),
    task [S, 1024], 'imgs' and value the integer 1."""
    import torch

    codes = lambda: torch.randint(0, OBS_CLASSES, (1, sequences, HORIZON, 1, CLIP_SIDE, CLIP_SIDE)).float()
    act = torch.cat(
        (
            torch.randint(0, act_classes, (1, sequences, 4 * HORIZON, 3)),
            torch.randint(0, GRIPPER_VALUES, (1, sequences, 4 * HORIZON, 1)),
        ),
        dim=-1,
    ).float()
    x = {"obs": codes(), "act": act, "imgs": torch.ones(1, dtype=torch.long)}
    return x, codes(), torch.randn(1, sequences, LANGUAGE_DIM), torch.ones(1, dtype=torch.long)


def sampling_condition():
    """What scripts/test_finetune_meta.py passes sample_mask for one environment:
    task = lang_feats.unsqueeze(0).repeat(n, 1, 1), [1, 1, 1024]; x_condition =
    vqvae.encode(clips).unsqueeze(1).unsqueeze(0), [1, 1, 1, 1, 24, 24] of codes."""
    import torch

    task = torch.randn(1, 1, LANGUAGE_DIM)
    x_condition = torch.randint(0, OBS_CLASSES, (1, 1, 1, 1, CLIP_SIDE, CLIP_SIDE))
    return task, x_condition


# --------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------


def timed_after_warmup(step, repeats):
    """`step` once, then its wall time in ms `repeats` times (as vpdd's bench times)."""
    step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append((time.perf_counter() - start) * 1e3)
    return times


def time_training_steps(diffusion, batch, repeats):
    """MetaworldTrainer.train's step on one batch: loss, backward, Adam step, zero_grad.

    Adam over all of diffusion.parameters(), as the trainer builds it; in
    fine-tuning p_θ1's parameters get no gradient (VideoDiffuserModel runs it
    under no_grad) and Adam skips them."""
    import torch

    optimizer = torch.optim.Adam(diffusion.parameters(), lr=LEARNING_RATE)

    def step():
        loss, _ = diffusion.loss(*batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        loss.item()

    return timed_after_warmup(step, repeats)


def time_pretraining_steps(official, diffusion, sequences, repeats, act_classes):
    return time_training_steps(diffusion, pretraining_batch(sequences), repeats)


def time_finetuning_steps(official, diffusion, sequences, repeats, act_classes):
    return time_training_steps(diffusion, finetuning_batch(sequences, act_classes), repeats)


def time_reverse_steps(official, diffusion, sequences, repeats, act_classes):
    """Reverse steps of the official sampler at batch `sequences`, from k = K−1 down.

    The set-up is GaussianVideoDiffusion.sample_mask's, line by line (self.shape,
    an all-mask log_z, the rearranged condition and task, predict_start_ wrapped
    in the truncation); then each timed step is that method's loop body,
    self.p_sample(log_z, t, task=task, x_condition=x_condition), whose output
    feeds the next as in the chain."""
    import einops
    import torch

    if repeats + 1 > diffusion.n_timesteps:  # the warm-up and each repeat take one step of the chain
        raise ValueError(f"--repeats {repeats}: the chain has only {diffusion.n_timesteps} steps")
    b = sequences
    task, x_condition = sampling_condition()
    task, x_condition = task.repeat(b, 1, 1), x_condition.repeat(1, b, 1, 1, 1, 1)
    diffusion.shape = (b, OBS_LENGTH + diffusion.horizon * diffusion.action_dim)
    zero_logits = torch.zeros((b, diffusion.num_classes - 1, diffusion.shape[1]))
    one_logits = torch.ones((b, 1, diffusion.shape[1]))
    log_z = torch.log(torch.cat((zero_logits, one_logits), dim=1))
    x_condition = einops.rearrange(x_condition, "i j h b k c -> (i j) (h b) k c")
    task = einops.rearrange(task, "i j d-> (i j) d")
    diffusion.predict_start_ = diffusion.predict_start_with_truncation(diffusion.predict_start, official.truncation)
    chain = {"log_z": log_z, "k": iter(reversed(range(diffusion.n_timesteps)))}

    def step():
        t = torch.full((b,), next(chain["k"]), dtype=torch.long)
        chain["log_z"] = diffusion.p_sample(chain["log_z"], t, task=task, x_condition=x_condition)

    with torch.no_grad():
        return timed_after_warmup(step, repeats)


def upper_median(values):
    return sorted(values)[len(values) // 2]


def vm_hwm_kib():
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


# --------------------------------------------------------------------------
# The child: one measurement in this process
# --------------------------------------------------------------------------


def measure_here(args):
    """One measurement (or, for `check`, every step once) in this process."""
    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    official = load_official_code(args.official, args.strict)
    if args.child == "check":
        return check_here(official, args.act_classes)
    spec = measurements()[args.child]
    diffusion = build_official_diffusion(official, args.act_classes, spec.pretrain)
    times = spec.timer(official, diffusion, spec.sequences, args.repeats, args.act_classes)
    return {
        "name": args.child,
        "what": spec.what,
        "sequences": spec.sequences,
        "median_ms": upper_median(times),
        "times_ms": times,
        "vm_hwm_kib": vm_hwm_kib(),
        "threads": torch.get_num_threads(),
        "shape": official_shape(diffusion),
        "stand_ins": official.stand_ins,
        "truncation": official.truncation,
    }


def check_here(official, act_classes):
    """Each measured step run once, untimed: a quick proof that the official code loads,
    builds and runs here, before a long interleaved run."""
    ran = {}
    for name, spec in measurements().items():
        diffusion = build_official_diffusion(official, act_classes, spec.pretrain)
        start = time.perf_counter()
        spec.timer(official, diffusion, spec.sequences, 0, act_classes)
        ran[name] = {"once_ms": (time.perf_counter() - start) * 1e3, "shape": official_shape(diffusion)}
    return {"name": "check", "ran": ran, "stand_ins": official.stand_ins, "truncation": official.truncation}


def run_child(args):
    try:
        result = measure_here(args)
        code = 0
    except LayoutError as e:
        result, code = {"name": args.child, "error": str(e)}, 2
    except Exception as e:
        import traceback

        traceback.print_exc()
        result, code = {"name": args.child, "error": f"{type(e).__name__}: {e}"}, 1
    Path(args.result).write_text(json.dumps(result))
    return code


# --------------------------------------------------------------------------
# The parent: each measurement in a fresh process
# --------------------------------------------------------------------------


def child_environment(threads):
    env = dict(os.environ)
    for key, value in MALLOC_ENV.items():
        env.setdefault(key, value)
    env.setdefault("OMP_NUM_THREADS", str(threads))
    env.setdefault("MKL_NUM_THREADS", str(threads))
    # A CPU comparison: no CUDA context in either process.
    env.setdefault("CUDA_VISIBLE_DEVICES", "")
    return env


def measure_in_fresh_process(name, args):
    """`name` measured in a child; its result with the child's peak RSS (wait4's ru_maxrss)."""
    with tempfile.TemporaryDirectory() as tmp:
        result_path = Path(tmp) / "result.json"
        command = [
            sys.executable, str(Path(__file__).resolve()), "--official", str(args.official),
            "--threads", str(args.threads), "--repeats", str(args.repeats), "--act-classes", str(args.act_classes),
            "--child", name, "--result", str(result_path),
        ] + (["--strict"] if args.strict else [])
        start = time.perf_counter()
        # The official code prints as it builds; stdout is kept for this script's summary.
        child = subprocess.Popen(command, env=child_environment(args.threads), stdout=sys.stderr)
        _, status, usage = os.wait4(child.pid, 0)
        child.returncode = os.waitstatus_to_exitcode(status)
        wall_s = time.perf_counter() - start
        result = (
            json.loads(result_path.read_text(encoding="utf-8")) if result_path.exists()
            else {"error": "the child wrote no result"}
        )
    if child.returncode != 0 or "error" in result:
        raise LayoutError(f"{name}: {result.get('error', f'the child exited with {child.returncode}')}")
    result["peak_rss_kib"] = usage.ru_maxrss  # KiB on Linux
    result["process_wall_s"] = wall_s
    return result


def torch_description(python):
    """Which torch the children import (without importing it in this process)."""
    code = (
        "import json, pathlib, torch; "
        "print(json.dumps({'version': torch.__version__, 'lib': str(pathlib.Path(torch.__file__).parent / 'lib')}))"
    )
    out = subprocess.run([python, "-c", code], capture_output=True, text=True)
    return json.loads(out.stdout) if out.returncode == 0 else {"error": out.stderr.strip()[-500:]}


def format_ms(ms):
    return f"{ms / 1e3:.2f} s" if ms >= 10_000 else f"{ms:.0f} ms"


def run_parent(args):
    check_checkout_layout(args.official)
    differences = configuration_differences(args.official)
    for d in differences:
        print(f"bench_official: warning: the checkout's configuration differs: {d}", file=sys.stderr)
    report = {
        "tool": "python/bench_official.py",
        "official": {
            "path": str(args.official), "commit": git_commit(args.official), "configuration_differences": differences,
        },
        "torch": torch_description(sys.executable),
        "threads": args.threads,
        "repeats": args.repeats,
        "act_classes": args.act_classes,
        "environment": {
            k: child_environment(args.threads)[k] for k in (*MALLOC_ENV, "OMP_NUM_THREADS", "CUDA_VISIBLE_DEVICES")
        },
        "measurements": [],
    }
    names = ["check"] if args.check else args.measurements
    for name in names:
        print(f"bench_official: {name} ...", file=sys.stderr)
        result = measure_in_fresh_process(name, args)
        report["measurements"].append(result)
        if name != "check":
            rss = result["peak_rss_kib"] / 2**20
            print(f"bench_official: {name}: median {format_ms(result['median_ms'])}, peak RSS {rss:.2f} GiB",
                  file=sys.stderr)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))
    if args.check:
        print(json.dumps(report["measurements"][0], indent=2))
        return 0
    print(f"Official VPDD code ({args.official}), {args.threads} thread(s), median of {args.repeats} after a warm-up")
    print("| work | median | peak RSS |")
    print("|---|---:|---:|")
    for m in report["measurements"]:
        print(f"| {m['what']} | {format_ms(m['median_ms'])} | {m['peak_rss_kib'] / 2**20:.2f} GiB |")
    stand_ins = {s["module"] for m in report["measurements"] for s in m.get("stand_ins", [])}
    if stand_ins:
        print(f"Stand-ins for imports the measured path does not call: {', '.join(sorted(stand_ins))}")
    return 0


def parse_arguments(argv):
    names = list(measurements())
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "measurements: " + ", ".join(names) + "\n\n"
            "The official code needs, in this Python (the vpdd .venv, so that both sides use one libtorch):\n"
            "  pip install einops 'transformers<5'   # a 4.x whose internals the official GPT2.py still finds\n"
            "Optional (else a recorded stand-in takes their place): pytorch_lightning, timm, scikit-video.\n\n"
            "Example:\n"
            "  .venv/bin/python python/bench_official.py --official ../VPDD --check\n"
            "  .venv/bin/python python/bench_official.py --official ../VPDD --threads 1 --json official.json"
        ),
    )
    parser.add_argument("--official", type=Path, required=True, help="a checkout of github.com/tinnerhrhe/VPDD")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads in each measurement (default 1)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs after the warm-up (default 5)")
    parser.add_argument("--json", type=Path, help="write the results here as JSON")
    parser.add_argument(
        "--measurements", type=lambda s: s.split(","), default=names,
        help="comma-separated, of: " + ", ".join(names) + " (default all)",
    )
    parser.add_argument(
        "--act-classes", type=int, default=DEFAULT_ACT_CLASSES,
        help="action bins (default 48, the README's pre-training --act_classes; its fine-tuning command leaves "
        "config/locomotion.py's 256)",
    )
    parser.add_argument(
        "--check", action="store_true",
        help="load the official code and run each measured step once, untimed; print the built shapes",
    )
    parser.add_argument(
        "--strict", action="store_true", help="refuse stand-ins: every import of the official files must be real"
    )
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    unknown = [m for m in args.measurements if m not in names]
    if unknown:
        parser.error(f"unknown measurement(s) {', '.join(unknown)}; known: {', '.join(names)}")
    if args.threads < 1 or args.repeats < 1:
        parser.error("--threads and --repeats must be at least 1")
    args.official = args.official.expanduser().resolve()
    return args


def main(argv=None):
    args = parse_arguments(sys.argv[1:] if argv is None else argv)
    if args.child:
        return run_child(args)
    try:
        return run_parent(args)
    except LayoutError as e:
        print(f"bench_official: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
