"""nerfstudio dataparser specification `atlasgs-data`."""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from atlasgs_ns.data.dataparser import AtlasGSDataParserConfig

atlasgs_data = DataParserSpecification(
    config=AtlasGSDataParserConfig(),
    description="Scene folder in the atlasgs_ns contract: images, COLMAP sparse/0, semantics and monocular priors.",
)
