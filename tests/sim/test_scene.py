import pytest

from singer.sim.room import build_room
from singer.sim.scene import UnknownQueryError


def test_unknown_query_is_bad_input_naming_the_known_targets():
    room = build_room(0, density=0.3)
    assert room.target("green clock").query == "green clock"
    with pytest.raises(UnknownQueryError) as err:
        room.target("purple giraffe")
    assert err.value.exit_code == 2
    assert "purple giraffe" in str(err.value) and "leafblower" in str(err.value)
