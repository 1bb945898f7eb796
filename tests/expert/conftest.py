import pytest

from dell_rl.data import keys


@pytest.fixture(params=keys.ABILITIES)
def ability(request) -> str:
    return request.param
