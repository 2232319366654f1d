"""sonar-mast3r: real-time metric 3D reconstruction from an imaging sonar and a camera.

Stages follow the data flow: ``io`` -> ``acoustic`` -> ``optical`` -> ``models`` -> ``fusion``
-> ``eval``; plus ``sim`` (synthetic tank), ``viz`` (viewer) and ``cli``.
"""

__version__ = "0.1.0"
