"""Pictures of labels, samples and predictions: pure numpy rasters drawn with OpenCV.

Every renderer returns an ``(H, W, 3)`` uint8 **RGB** image (the order of
:data:`datatools.classes.OCC_COLORS` and of TensorBoard's ``add_image(..., dataformats="HWC")``);
:func:`datatools.viz.image_io.write_png` converts to OpenCV's BGR only when writing.

Why numpy + OpenCV rather than matplotlib: every picture is an exact affine map of metres to pixels
(:class:`datatools.viz.bev_view.BevView`), so tests can check that a voxel lands on a given pixel in
its class colour; a full picture takes milliseconds on a CPU with no display; and nothing depends on
a font cache or a GUI backend.

Modules: :mod:`palette` (colour tables), :mod:`legend` (legends, titles, panel layout),
:mod:`bev_view` (metres <-> pixels, axes, scale bar), :mod:`bev` (occupancy, boxes, map, trajectories,
points seen from above), :mod:`voxels3d` (oblique shaded voxel render), :mod:`cameras` (projection
into the six images), :mod:`future` (future occupancy, visibility masks, flow), :mod:`compare`
(prediction versus truth), :mod:`sample` (what a picture is made from), :mod:`show` (all pictures of
one sample), :mod:`inputs` (reading samples from a dataroot or a label store), :mod:`image_io`
(PNG writing, with palette PNGs for documentation).

The 3D view is a numpy painter's-algorithm renderer (see :mod:`voxels3d` for why not open3d or
matplotlib).
"""
