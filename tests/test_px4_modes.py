import pytest

from bridge.types import FlightMode
from drivers.vehicle import px4_modes as m


def test_offboard_matches_px4_value():
    # docs/dependencies.md: MAVSDK reads 393216 as OFFBOARD.
    assert m.custom_mode(FlightMode.OFFBOARD) == 393216
    assert m.decode(393216) is FlightMode.OFFBOARD


@pytest.mark.parametrize("mode", [x for x in FlightMode if x is not FlightMode.UNKNOWN])
def test_roundtrip(mode):
    assert m.decode(m.custom_mode(mode)) is mode
    main, sub = m.encode(mode)
    assert m.decode_set_mode(main, sub) is mode


def test_unknown():
    assert m.decode(99 << 16) is FlightMode.UNKNOWN
    with pytest.raises(ValueError):
        m.encode(FlightMode.UNKNOWN)
