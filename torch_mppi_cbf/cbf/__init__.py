"""Control barrier functions: barriers and obstacle shapes, the CBF condition rows, the projection onto them."""

from .stopping import StoppingDistance as StoppingDistance
