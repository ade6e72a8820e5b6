"""NumPy array aliases used in signatures (after av2 ``utils/typing.py``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

NDArrayFloat = npt.NDArray[np.float64]
NDArrayBool = npt.NDArray[np.bool_]
NDArrayInt = npt.NDArray[np.int64]
NDArrayAny = npt.NDArray[Any]
