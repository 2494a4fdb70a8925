from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.zonotope import Zonotope
