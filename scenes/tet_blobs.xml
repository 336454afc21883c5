<?xml version="1.0" encoding="utf-8"?>
<!--
  Section 5 of the paper: the four tetrahedron blobs from scattered samples. The mesh
  data/blobs_scattered.vtu is mitsuba_trilinear.examples.demo.scattered_blobs(): the blob function
  at 3000 random points of [-1, 1]^3 and the box corners, Delaunay-tetrahedralised; the
  isosurface of its piecewise-linear interpolant is ray traced tetrahedron by tetrahedron.
  Needs meshio (pip install ".[tet]").

  mitsuba-trilinear render scenes/tet_blobs.xml -o out/tet_blobs.exr -D iso=0.25
-->
<scene version="3.0.0">
    <default name="iso" value="0.25"/>
    <default name="spp" value="64"/>
    <default name="res" value="384"/>

    <integrator type="iso_path">
        <integer name="max_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="36"/>
        <transform name="to_world">
            <lookat origin="3, 2.2, 4.2" target="0, -0.25, 0" up="0, 1, 0"/>
        </transform>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <string name="pixel_format" value="rgba"/>
        </film>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
    </sensor>

    <!-- the isosurface of the mesh; object space is the mesh's own coordinates -->
    <shape type="tetrahedral" id="blobs">
        <string name="filename" value="data/blobs_scattered.vtu"/>
        <string name="values" value="f"/>
        <float name="iso" value="$iso"/>
        <string name="normals" value="smooth"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.12"/>
            <rgb name="diffuse_reflectance" value="0.12, 0.32, 0.70"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="20"/>
            <rotate x="1" angle="-90"/>
            <translate value="0, -1, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.55, 0.55"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="1.2"/>
            <rotate x="1" angle="90"/>
            <translate value="-1, 4, 1.5"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="14, 13, 11.5"/>
        </emitter>
    </shape>

    <emitter type="constant" id="sky">
        <rgb name="radiance" value="0.22, 0.26, 0.33"/>
    </emitter>
</scene>
