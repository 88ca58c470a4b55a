"""`atlasgs-process-data`: a video or a folder of photos -> a scene in the contract, through pycolmap."""
