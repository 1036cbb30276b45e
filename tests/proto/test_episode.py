import pydantic
import pytest

from proto.episode import EpisodeSpec


def test_schema_example_is_a_valid_spec():
    example = EpisodeSpec.model_json_schema()["examples"][0]
    spec = EpisodeSpec.model_validate(example)
    assert spec.kind == "challenging"
    assert EpisodeSpec.model_validate_json(spec.model_dump_json()) == spec


@pytest.mark.parametrize(
    "change",
    [{"kind": "scary"}, {"traffic_seed": -1}, {"start_s": -2.0}, {"surprise": 1}],
)
def test_bad_specs_are_rejected_naming_the_field(change):
    data = EpisodeSpec.model_json_schema()["examples"][0] | change
    with pytest.raises(pydantic.ValidationError) as err:
        EpisodeSpec.model_validate(data)
    assert next(iter(change)) in str(err.value)
