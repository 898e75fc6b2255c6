"""Array aliases shared by the optimizer modules."""

import numpy as np
import numpy.typing as npt

#: A float64 array of any shape.
FloatArray = npt.NDArray[np.float64]
