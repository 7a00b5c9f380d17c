"""contactkit: a data pipeline and training platform for robots that reason
about contact through deformation (thesis: "Joint Deformation and Contact
Reasoning for Robotic Manipulation").

Subpackages: ``geometry``, ``pipeline``, ``sim``, ``datasets``, ``models``,
``train``, ``serve``. Heavy dependencies are imported lazily inside them, so
``import contactkit`` stays cheap (the robot PC installs only ``serve``).
"""

__version__ = "0.1.0"
