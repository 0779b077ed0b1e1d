"""Libraries shared by the services. Nothing here imports `services`."""

from common import numerics

numerics.pin_aten()  # before PyTorch's first vectorised op in any process of the project
