import pydantic
import pytest

from proto import edit
from proto.edit import SCHEMA_VERSION, EditRequest, EditResponse, check_schema_version

MODELS = [
    edit.VehicleState,
    edit.VehicleSpec,
    edit.Trajectory,
    edit.PostprocessStages,
    edit.BevImage,
    edit.EditRequest,
    edit.TokenUsage,
    edit.EditResponse,
]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.__name__)
def test_every_schema_example_is_a_valid_instance(model):
    examples = model.model_json_schema()["examples"]
    assert examples
    for example in examples:
        instance = model.model_validate(example)
        assert model.model_validate_json(instance.model_dump_json()) == instance


def test_mismatched_major_version_is_a_clear_error():
    data = EditRequest.model_json_schema()["examples"][0] | {"schema_version": "2.0"}
    with pytest.raises(pydantic.ValidationError, match=rf"'2.0'.*'{SCHEMA_VERSION}'"):
        EditRequest.model_validate(data)
    check_schema_version("1.7")  # a newer minor version is compatible


def test_horizon_must_match_t_base():
    data = EditRequest.model_json_schema()["examples"][0] | {"horizon": 40}
    with pytest.raises(pydantic.ValidationError, match="horizon"):
        EditRequest.model_validate(data)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_trajectories_are_rejected(bad):
    data = EditResponse.model_json_schema()["examples"][0]
    data = data | {"t_final": data["t_final"] | {"x": [bad, 0.0, 0.0, 0.0]}}
    with pytest.raises(pydantic.ValidationError):
        EditResponse.model_validate(data)


def test_trajectory_fields_must_have_equal_lengths():
    with pytest.raises(pydantic.ValidationError, match="'y' has 1 frames"):
        edit.Trajectory(fps=15, x=[0.0, 1.0], y=[0.0])


def test_co_edit_gives_the_co_agent_or_names_the_ids_present():
    data = EditResponse.model_json_schema()["examples"][0]
    r2 = {"agent_id": "R2", "status": "fallback", "reason": "invalid answer", "t_final": data["t_final"]}
    r3 = r2 | {"agent_id": "R3", "status": "edited", "reason": None}
    response = EditResponse.model_validate(data | {"co_agents": [r2, r3]})
    assert response.co_edit("R3") is response.co_agents[1]
    assert response.co_edit("R2").status == "fallback"
    with pytest.raises(KeyError, match=r"no co-agent 'R4'; its co-agents are \['R2', 'R3'\]"):
        response.co_edit("R4")
    with pytest.raises(KeyError, match=r"no co-agent 'R2'; its co-agents are \[\]"):
        EditResponse.model_validate(data).co_edit("R2")
