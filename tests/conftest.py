import pytest

from plant import CylinderParams


@pytest.fixture(scope="session")
def paper():
    """The paper's cylinder (MODEL.md defaults)."""
    return CylinderParams()
