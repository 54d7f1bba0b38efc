"""The settings of every configurable part besides the method, each declared once as a typed configuration whose
fields are also the command line's options (`omnieqa.cli.options` builds them).

A field's `description` is its option's help, its default the option's default; `json_schema_extra` holds what
the command line needs besides: "cli" (the flag, when not `--field-name`: "--refine/--no-refine"), "short"
("-k"), "show" (the default as `--help` shows it, where the value alone does not say it: "the method's, 5") and
"envvar". A setting that several commands take is one field here, so it is spelled, described and defaulted the
same in all of them (tests/test_cli_options.py checks that). The method's own settings (k, gamma, tau, ...) are
overrides of the chosen preset: their default None means "the method's", the value `MethodConfig` declares.

Importing this module costs only pydantic: the command line builds its help from it.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from ..presets import preset_names
from .method import MethodConfig, SelectorConfig


def option(default, help: str, *, cli: str | None = None, short: str | None = None, show: str | None = None,
           envvar: str | None = None):
    """A field that is also a command-line option: `help` its help text; see the module docstring for the rest."""
    extra = {key: value for key, value in (("cli", cli), ("short", short), ("show", show), ("envvar", envvar))
             if value is not None}
    return Field(default, description=help, json_schema_extra=extra)


def _method_default(config: type[BaseModel], name: str) -> str:
    """How `--help` shows an override's default: "the method's, <the config's own default>"."""
    return f"the method's, {config.model_fields[name].default}"


class KValues(tuple):
    """K values as `-k` takes them: "5", "1,3,5" or "1-10" (sorted, without repeats)."""

    @classmethod
    def parse(cls, text: "str | KValues") -> "KValues":
        """The K values of `text`; ValueError (shown by the command line as an invalid -k value) otherwise."""
        if isinstance(text, KValues):
            return text
        values: list[int] = []
        for part in str(text).split(","):
            a, dash, b = part.strip().partition("-")
            if not a.isdigit() or (dash and not b.isdigit()):
                raise ValueError(f"{text!r}: expected K values like 5, 1,3,5 or 1-10")
            values += list(range(int(a), int(b) + 1)) if dash else [int(a)]
        return cls(sorted(set(values)))


class _Part(BaseModel):
    # values come from the command line, already converted to their types by it; a part's validator is built when
    # the part is first made (defer_build), so a command builds only those of the parts it takes
    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True, defer_build=True)


class MethodPart(_Part):
    """Which method, and the settings of its selector that a command may override."""

    method: list[str] | None = option(None, f"Preset ({', '.join(preset_names())}) or a variant of one: "
                                      "ours:tau=0.9,uniform=index (any method or selector setting); repeatable in "
                                      "eval run.", show="ours")
    config: Path | None = option(None, "Your own preset: a JSON file in the schema of omnieqa/presets/*.json, used "
                                 "instead of --method; the options given here override it.", show="none")
    k: KValues | None = option(None, "How many views: 5, or for eval run several K values (1,3,5 or 1-10).",
                               short="-k", show=_method_default(MethodConfig, "k"))
    gamma: float | None = option(None, "DAGS threshold on the match probability, in [0, 1] (on the cosine for a "
                                 "model with no probability: a CLIP checkpoint with no fitted calibration; a "
                                 "method with threshold_on=score takes any value on its raw score).",
                                 show=_method_default(SelectorConfig, "gamma"))
    tau: float | None = option(None, "DAGS similarity threshold, a cosine in [-1, 1].",
                               show=_method_default(SelectorConfig, "tau"))
    shortlist: int | None = option(None, "BLIP-2: rank every view by ITC and run ITM on the N best only (views "
                                   "outside get probability 0); a variant sets it too: ours:shortlist=256.",
                                   show="none: ITM on every view")
    refine: bool | None = option(None, "Refine each selected view's direction and field of view towards the "
                                 "question (coarse to fine; preset ours-refine).", cli="--refine/--no-refine",
                                 show="the method's; on in ours-refine")


class ProjectionPart(_Part):
    """How frames become candidate views: overrides of the method's (or, without a method, its defaults)."""

    candidates: str | None = option(None, "Candidate layout: cube, ring:N (N horizontal 90-degree views and top "
                                    "and bottom), views:y45p0f90,... , local:<layout .json file>, or frames (perspective "
                                    "episodes always use frames); part of the memory's key.",
                                    show=_method_default(MethodConfig, "candidates"))
    face_size: int | None = option(None, "Cube face size in px.", show="a quarter of the frame width")
    interpolation: str | None = option(None, "nearest, bilinear or bicubic; part of the memory's key.",
                                       show=_method_default(MethodConfig, "interpolation"))


class RelevancePart(_Part):
    """The relevance model and what its memory keeps."""

    model: str | None = option(None, "Relevance model spec, overriding the method's: blip2:<hub id or "
                               "local:folder>[+local:<adapter>], clip:..., siglip:..., or lite: offline, int8 on the CPU (ImageNet "
                               "labels of EfficientNet-Lite0 matched to the question by MiniLM): finds large "
                               "furniture and fixtures, misses small objects, colours and text (its recall: "
                               "docs/lite.md). ingest builds the episode's memory with it; serve keeps "
                               "it loaded for every method.", short="-m",
                               show="the method's; ingest: none (no memory); serve: lite")
    keep: str = option("all", "all, or embeddings: a disk budget that recomputes vision states on demand; part of "
                       "the memory's key.")
    ram_budget: str = option("auto", "RAM the memory's vision states (BLIP-2) may take while questions are scored, "
                             "e.g. 8G; beyond it they stay memory-mapped from the frame files (docs/scale.md).",
                             show="auto: half the available RAM")
    device_budget: str = option("auto", "GPU memory the vision states may take; beyond it they stay in RAM and "
                                "move to the GPU chunk by chunk.", show="auto: half the free GPU memory")

    def budget(self):
        """The `omnieqa.residency.MemoryBudget` of these settings (ParameterError for a bad size)."""
        from ..residency import MemoryBudget

        return MemoryBudget.parse(self.ram_budget, self.device_budget)


class AnswererPart(_Part):
    """Who answers, and where an OpenAI-compatible server is."""

    answerer: str | None = option(None, "hf:<hub id or local:folder>, openai:<model> or blind:<answerer spec>; ask and "
                                  "eval run require one.", short="-a", show="none (serve: /ask refuses)")
    base_url: str | None = option(None, "The OpenAI-compatible server of openai: answerers, judges and labellers; "
                                  "the key comes from $OPENAI_API_KEY.", envvar="OPENAI_BASE_URL",
                                  show="$OPENAI_BASE_URL, else https://api.openai.com/v1")
    prompt: Path | None = option(None, "Prompt template with {question}.", show="OpenEQA's multi-frame prompt")


class JudgePart(_Part):
    """LLM-Match, and the LLM that labels training questions."""

    judge: str = option(..., "openai:<model>: the LLM that marks predictions (eval judge, e.g. "
                        "openai:gpt-4-turbo-2024-04-09) or labels questions SPECIFIC or GENERIC (train filter).")
    judge_cache: Path | None = option(None, "Judgement cache JSONL.", show="beside --out")
    retries: int = option(2, "Asks again this often for an unusable reply.")
    openeqa_truncation: bool = option(True, "Cut each prediction after its last period before judging, as "
                                      "OpenEQA's evaluate-predictions.py does (--no-openeqa-truncation: judge "
                                      "predictions whole).", cli="--openeqa-truncation/--no-openeqa-truncation")
    strict_marks: bool = option(False, "Ask again for a mark outside 1-5 (and record a failure if it stays so) "
                                "instead of clipping it into 1-5 as OpenEQA does.")


class RunPart(_Part):
    """Where a command writes and keeps things, on which device, and how it reports."""

    out: Path | None = option(None, "Where the command writes (its description says what).", short="-o",
                              show="runs/<command> for ingest, project and eval report; select and ask: no report; "
                                   "required by the others")
    cache: Path | None = option(None, "Cache folder: memories and all else omnieqa keeps (serve: also the streamed "
                                "episodes).", show="$OMNIEQA_CACHE or ~/.cache/omnieqa")
    device: str | None = option(None, "cpu, cuda, cuda:1 ...", show="cuda when available")
    quiet: bool = option(False, "No progress bars.", short="-q")
    as_json: bool = option(False, "Print exactly one JSON object to stdout.", cli="--json")
    scores: bool = option(False, "With --json: include every candidate's scores.")
    no_ingest: bool = option(False, "Use only an existing memory; fail if there is none.")


class EnginePart(_Part):
    """How work is spread: this process or a Ray cluster, and this machine's share."""

    engine: str = option("local", "local (this process: decoding in threads ahead of the model) or ray (a Ray "
                         "cluster; pip install 'omnieqa[ray]'; eval run: episodes are spread over actors holding the "
                         "relevance models, answers stay here).")
    ray_address: str | None = option(None, "With --engine ray: the cluster's head, host:port, ray://host:port or "
                                     "auto.", show="start a local Ray")
    actors: int = option(1, "With --engine ray: actors holding the model (one GPU each on GPU nodes).")
    shard: str = option("0/1", "i/n: this machine's share of the episodes.")


class RecordingPart(_Part):
    """How a recording (a video file or a ROS bag) becomes an episode (`omnieqa.recordings.RecordingOptions`)."""

    fps: float = option(1.0, "Recordings: frames taken per second of recording time (the frame on screen at t = 0, "
                        "1/F, 2/F, ...).")
    stereo: str = option("mono", "Videos: mono (2:1), or top-bottom (a 1:1 stereo video: the top eye).")
    topic: str | None = option(None, "Bags: the image topic.", show="the bag's only one")
    world_frame: str | None = option(None, "Bags: the tf world frame of the poses.", show="map, else odom")
    pose_topic: str | None = option(None, "Bags: poses from this nav_msgs/Odometry or geometry_msgs/PoseStamped "
                                    "topic instead of /tf.", show="none")

    def options(self):
        """The `RecordingOptions` these settings make (checked there)."""
        from ..recordings import RecordingOptions

        return RecordingOptions(**self.model_dump())


class IngestPart(_Part):
    """What `ingest` reads and writes besides the memory."""

    episodes_root: Path | None = option(None, "Also ingest every episode folder below this one (outputs in "
                                        "--out/<path below it>).", show="none")
    no_rotation: bool = option(False, "Drop frames turned in place (needs poses).")
    save_faces: bool = option(False, "Also write every candidate view as a PNG.")


class EvalPart(_Part):
    """Which OpenEQA questions an evaluation runs, in which settings."""

    frames_root: Path = option(..., "Folder holding the episodes as OpenEQA lays them out "
                               "(hm3d-v0/<episode>/NNNNN-rgb.png ...), or as recordings "
                               "(hm3d-v0/<episode>.mp4, .bag, .mcap).")
    setting: list[str] = option(["original"], "original and/or no-rotation; repeatable.")
    source: str = option("hm3d", "hm3d, scannet or all.")
    subset: str | None = option(None, "a-eqa: the 184-question subset.", show="all questions")
    questions: Path | None = option(None, "Another question file in OpenEQA's schema.", show="OpenEQA's")
    limit: int | None = option(None, "Only the first N questions (a trial run).", show="all")
    strict: bool = option(False, "Fail on a missing episode instead of skipping it.")


class TrainPart(_Part):
    """VQAv2 data and the fine-tuning's settings (`omnieqa.training.trainer.TrainConfig` checks them)."""

    vqav2: Path = option(..., "Folder with the VQAv2 question and annotation files.")
    split: str = option("train", "VQAv2 split.")
    images: Path | None = option(None, "COCO image folder.", show="VQAV2/<split>2014")
    verified: Path | None = option(None, "The verified GENERIC list: write the training pairs.", show="none")
    questions_per_request: int = option(50, "Questions the labeller classifies per request.")
    pairs: Path | None = option(None, "Filtered pairs (train_pairs.jsonl of `train filter`).", show="all of VQAV2")
    base: str = option("Salesforce/blip2-itm-vit-g-coco", "Base checkpoint (hub id or folder).")
    epochs: int = option(10, "Passes over the training pairs.")
    lr: float = option(1e-4, "AdamW learning rate (10% warm-up, then cosine).")
    batch_size: int = option(16, "Pairs per optimiser step (before --grad-accum).")
    grad_accum: int = option(1, "Batches accumulated per optimiser step.")
    qformer_chunk: int = option(64, "Pairs per Q-Former pass.")
    checkpoint_every: int = option(500, "Steps between checkpoints.")
    max_steps: int | None = option(None, "Stop after this many steps.", show="all epochs")
    val_fraction: float = option(0.05, "Share of the pairs held out for validation.")
    seed: int = option(1234, "Random seed of the split and the shuffling.")


class RenderPart(_Part):
    """How HM3D scenes are rendered at OpenEQA's poses."""

    poses: Path = option(..., "Folder of NNNNN.txt 4x4 camera-to-world poses or OpenEQA NNNNN.pkl agent states.")
    states_root: Path = option(..., "Folder holding OpenEQA's states or pose files (hm3d-v0/<episode>/NNNNN.pkl or "
                               "NNNNN.txt).")
    scenes_root: Path = option(..., "Folder holding the hm3d-val-glb-v0.2 scenes (searched for <scene>.glb).")
    episode: list[str] | None = option(None, "hm3d-v0/<episode>; repeatable.",
                                       show="all HM3D episodes of the question set")
    width: int = option(2048, "Equirectangular frame width in px (height = width / 2).")
    up: str = option("z", "z: the scene is stored z-up (HM3D), y: standard y-up glTF.")
    perspective: str | None = option(None, "WxH: render pinhole frames (e.g. 1920x1080, OpenEQA's) instead of "
                                     "equirectangular ones.", show="off")
    hfov: float = option(90.0, "Horizontal field of view of pinhole frames, degrees: of the perspective frames "
                         "render makes, or of the episode's own frames that render check compares (OpenEQA's HM3D frames: 90).")
    gpu: bool = option(False, "Require a GPU's EGL instead of Mesa's llvmpipe.")
    overwrite: bool = option(False, "Render every frame again, also where --out holds frames rendered with other "
                             "settings (refused without it).")
    frames: int = option(5, "How many evenly spaced frames to compare.")


class ServePart(_Part):
    """The HTTP service's own settings (`omnieqa.service.ServeConfig` holds the resolved ones)."""

    host: str = option("127.0.0.1", "Address to bind; anything but loopback needs a token.")
    port: int = option(8080, "TCP port.")
    data: list[Path] | None = option(None, "A folder whose episodes may be opened by path, besides the cache; "
                                         "repeatable.", show="none")
    token: str | None = option(None, "Bearer token every route but /healthz requires; required off loopback, with "
                               "at least 16 characters there.", envvar="OMNIEQA_TOKEN", show="none")
    max_upload_mb: float = option(32.0, "Largest request body in MB.")
    batch_frames: int = option(8, "Frames encoded per published memory snapshot.")
