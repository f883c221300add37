"""`endowam-push-checkpoint`: publish a pretrained_model folder to the Hugging Face Hub the way lerobot-train does.

    endowam-push-checkpoint --checkpoint checkpoints/endowam_small --repo-id <user>/endowam_small [--private]

LeRobot's own path, as at the end of `lerobot-train --policy.push_to_hub=true`: the policy's
`push_model_to_hub(train_config)` (weights, config, train config, model card) and the pre- and
post-processor pipelines' `push_to_hub`. Afterwards `lerobot-eval --policy.path=<user>/endowam_small`
loads it from the Hub (or from a local cache with HF_HUB_OFFLINE=1). Needs a Hub token
(`hf auth login` or HF_TOKEN) and the network: both are checked first, before anything is loaded;
nothing else in this project uploads.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

NO_HUB = 2  # exit status when the Hub cannot be reached or written to (as argparse's usage errors)


def hub_problem() -> str | None:
    """What stops an upload before it starts (offline mode, no token), with what to do; None if nothing."""
    from huggingface_hub import constants, get_token

    problems = []
    offline = os.environ.get("HF_HUB_OFFLINE", "").strip().upper() in ("1", "ON", "YES", "TRUE")
    if constants.HF_HUB_OFFLINE or offline:
        problems.append(
            "HF_HUB_OFFLINE is set, so nothing can be uploaded: unset it (`unset HF_HUB_OFFLINE`)"
        )
    if not get_token():
        problems.append(
            "no Hugging Face token is found: log in with `hf auth login` (a token with write "
            "access) or set HF_TOKEN"
        )
    return "; ".join(problems) + ", then run this command again" if problems else None


def push(checkpoint: Path, repo_id: str, private: bool = False) -> str:
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_endowam.plugin import register
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    register()  # the train config names the env type
    policy = EndoWAMPolicy.from_pretrained(checkpoint)
    policy.config.repo_id, policy.config.private = repo_id, private
    cfg = TrainPipelineConfig.from_pretrained(checkpoint)
    cfg.policy = policy.config
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    policy.push_model_to_hub(cfg)
    pre.push_to_hub(repo_id, private=private)
    post.push_to_hub(repo_id, private=private)
    return repo_id


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder")
    p.add_argument("--repo-id", required=True, help="<user or org>/<name> on the Hub")
    p.add_argument("--private", action="store_true")
    args = p.parse_args(argv)
    for name in ("config.json", "model.safetensors", "train_config.json"):
        if not (args.checkpoint / name).is_file():
            p.error(
                f"--checkpoint {args.checkpoint} has no {name}: pass a lerobot-train pretrained_model folder"
            )
    if args.repo_id.count("/") != 1 or not all(args.repo_id.split("/")):
        p.error(f"--repo-id {args.repo_id!r}: expected <user or org>/<name>")
    problem = hub_problem()
    if problem:
        p.exit(NO_HUB, f"endowam-push-checkpoint: cannot push to the Hub: {problem}.\n")
    print(f"pushed to https://huggingface.co/{push(args.checkpoint, args.repo_id, args.private)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
