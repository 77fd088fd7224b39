"""BOP's file formats (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):
one reader per format (``io``; PLY meshes: ``ply``, the project's one PLY parser) and the
writers paired with them (``write``). numpy only."""
