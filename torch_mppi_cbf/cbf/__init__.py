"""Control barrier functions: barriers and obstacle shapes, the CBF condition rows, the projection onto them."""

from .footprint import BodyBarrier as BodyBarrier, Footprint as Footprint
from .stopping import StoppingDistance as StoppingDistance
