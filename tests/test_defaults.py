"""Each stage's defaults are its library's: where a stage's Params repeat a library config's
settings (train: TrainConfig and FieldConfig; depth: DepthConfig; the scene's sensor:
SensorModel), their defaults agree; where a stage nests the library's config (grasp, execute),
there is only that one definition."""

import dataclasses

import pytest


def _defaults(cls) -> dict:
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _shared(stage_cls, library_cls, skip=()) -> list[tuple[str, object, object]]:
    ours, theirs = _defaults(stage_cls), _defaults(library_cls)
    return [(k, ours[k], theirs[k]) for k in sorted(ours.keys() & theirs.keys()) if k not in skip]


def test_the_train_stage_defaults_are_the_trainers_and_the_fields():
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig
    from pipeline.stages import train

    # seed: unset in the stage means the pipeline's seed. Sizes unset in the stage are the
    # device's (DEVICE_DEFAULTS): the CPU's are the libraries' defaults.
    device = train.DEVICE_DEFAULTS["cpu"]
    shared = _shared(train.Params, TrainConfig, skip={"seed"}) + _shared(train.Params, FieldConfig)
    assert len(shared) >= 20, shared
    for key, ours, theirs in shared:
        if ours is None:
            assert device[key] == theirs, (key, device[key], theirs)
        else:
            assert ours == theirs, (key, ours, theirs)
    assert TrainConfig.max_rays == max(8192, device["target_samples"] // 4)  # as the stage derives it


def test_the_depth_stage_defaults_are_the_renderers():
    from pipeline.nerf.depth_renderer import DepthConfig
    from pipeline.stages import depth

    shared = _shared(depth.Params, DepthConfig)
    assert {k for k, _, _ in shared} == {"threshold", "step", "refine", "min_opacity"}
    assert all(ours == theirs for _, ours, theirs in shared), shared


def test_the_scene_sensor_defaults_are_the_sensor_models():
    from pipeline.scenes.renderer import SensorModel
    from pipeline.stages.scene import SensorParams

    shared = _shared(SensorParams, SensorModel)
    assert {k for k, _, _ in shared} == {"projector_baseline", "grazing_deg", "highlight_radiance", "noise_sigma"}
    assert all(ours == theirs for _, ours, theirs in shared), shared


@pytest.mark.parametrize("kind, nested", [
    ("grasp", {"cem": "CemConfig", "sampler": "SamplerConfig", "quality": "QualityConfig",
               "collision": "CollisionConfig"}),
    ("execute", {"trial": "TrialConfig", "sim": "SimConfig", "ik": "IkConfig"}),
])
def test_grasp_and_execute_nest_their_library_configs_whole(kind, nested):
    import importlib

    module = importlib.import_module(f"pipeline.stages.{kind}")
    fields = {f.name: f for f in dataclasses.fields(module.Params)}
    for name, cls in nested.items():
        assert fields[name].default_factory.__name__ == cls, (kind, name)


def test_the_grasp_and_declutter_stages_plan_with_one_definition():
    from pipeline.grasp.policy import PlanConfig
    from pipeline.stages import declutter, grasp

    assert issubclass(grasp.Params, PlanConfig)
    fields = {f.name: f for f in dataclasses.fields(declutter.Params)}
    assert fields["plan"].default_factory is PlanConfig
    for name, cls in (("trial", "TrialConfig"), ("sim", "SimConfig"), ("ik", "IkConfig")):
        assert fields[name].default_factory.__name__ == cls
