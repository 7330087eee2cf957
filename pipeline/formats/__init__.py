"""File formats shared between stages: transforms.json, depth maps, camera files."""
