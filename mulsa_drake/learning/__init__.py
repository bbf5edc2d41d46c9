"""Learning side of mulsa_drake: episodes, window loader, policies, checkpoints, training.

Independent of the simulator. See ``docs/learning.md``.
"""

from mulsa_drake.learning.checkpoint import (
    Checkpoint,
    load_checkpoint,
    load_policy,
    read_meta,
    save_checkpoint,
)
from mulsa_drake.learning.dataset import (
    Batch,
    FrameSharingBatchSampler,
    RandomBatchSampler,
    SharedFrames,
    WindowConfig,
    WindowDataset,
    parse_modalities,
    split_by_episode,
)
from mulsa_drake.learning.episode import (
    ACTION_DIMS,
    FEATURE_KEYS,
    Episode,
    action_to_class,
    class_to_action,
    num_classes,
    synthetic_episode,
)
from mulsa_drake.learning.inference import ObservationPreprocessor, StreamingPolicy
from mulsa_drake.learning.models import (
    METHODS,
    ModelConfig,
    PolicyNet,
    PolicyOutput,
    aggregate_attention_per_modality,
    build_model,
    class_weights_from_counts,
    count_parameters,
    policy_loss,
)
from mulsa_drake.learning.train import (
    TrainConfig,
    TrainResult,
    evaluate,
    make_train_config,
    train,
    train_from_args,
)

__all__ = [
    "ACTION_DIMS", "FEATURE_KEYS", "METHODS", "Batch", "Checkpoint", "Episode",
    "FrameSharingBatchSampler", "ModelConfig", "ObservationPreprocessor", "PolicyNet",
    "PolicyOutput", "RandomBatchSampler", "SharedFrames", "StreamingPolicy", "TrainConfig",
    "TrainResult", "WindowConfig", "WindowDataset", "action_to_class",
    "aggregate_attention_per_modality", "build_model", "class_to_action",
    "class_weights_from_counts", "count_parameters", "evaluate", "load_checkpoint",
    "load_policy", "make_train_config", "num_classes", "parse_modalities", "policy_loss",
    "read_meta", "save_checkpoint", "split_by_episode", "synthetic_episode", "train",
    "train_from_args",
]
