"""Fine-tune the DMS generator on stereo shards (Ray Train v2; resumable).

    python jobs/train_generator.py --config conf/generator/sd2_kitti.yaml \
        --data /data/shards/kitti15 --output /runs/generator model.pretrained=/models/sd2

Re-running the same command resumes from the latest checkpoint in --output (--data, --output: paths or
s3:// URIs). --export DIR then writes the inference model (EMA UNet, fp16) to DIR; --make-tiny-data DIR
trains on the bundled tiny model's training shards (written there if absent). SIGTERM: MLflow run KILLED."""

from __future__ import annotations

from dms_ray import tracking
from dms_ray.cli import config_from_args, fail, job_parser
from dms_ray.distributed.train_generator import ResourceError, TrainDataError, run
from dms_ray.generator.checkpoints import InitFromError, export_model
from dms_ray.generator.config import FLAGS, GeneratorJobConfig
from dms_ray.generator.tiny_data import tiny_training_shards


def main(argv: list[str] | None = None) -> int:
    parser = job_parser(__doc__, FLAGS, default_config="conf/generator/tiny.yaml")
    parser.add_argument("--make-tiny-data", metavar="DIR", help="write the tiny training set, train on it")
    parser.add_argument("--export", metavar="DIR", help="export the final model to DIR")
    args = parser.parse_args(argv)
    if args.make_tiny_data:  # written once, reused
        args.overrides.insert(0, tiny_training_shards(args.make_tiny_data))
    cfg = config_from_args(GeneratorJobConfig, args, FLAGS)
    try:
        with tracking.stop_signals():  # SIGTERM unwinds like Ctrl-C: the MLflow run ends KILLED
            result = run(cfg)
    except (InitFromError, ResourceError, TrainDataError, tracking.Interrupted) as exc:  # exit 2
        return fail("train_generator", exc, getattr(exc, "exit_code", 2))
    print(f"done: global_step {int(result.get('global_step', 0))}, checkpoint {result.get('checkpoint')}")
    if args.export and result.get("checkpoint"):
        print(f"exported to {export_model(result['checkpoint'], args.export)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
