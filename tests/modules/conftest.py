import pytest
from random_obs import random_obs


@pytest.fixture
def obs():
    return random_obs
