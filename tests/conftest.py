import pytest
import torch


@pytest.fixture(scope="session")
def anny64():
    import kama

    return kama.load_body("anny", dtype=torch.float64)


@pytest.fixture(scope="session")
def anny32():
    import kama

    return kama.load_body("anny", dtype=torch.float32)
