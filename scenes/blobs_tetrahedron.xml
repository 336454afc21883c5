<?xml version="1.0" encoding="utf-8"?>
<!--
  Fig. 3: four exponential blobs at the vertices of a regular tetrahedron
  (the same scene as mitsuba_trilinear.examples.demo.paper_scene("tetrahedron", iso)).

  The volume data/blobs_tetrahedron.npy (64^3 float32, [z, y, x]) is
  mitsuba_trilinear.data.blobs("tetrahedron", 64): it samples the blob function on
  [-1, 1]^3, so the grid box is placed there. Paper iso values: 0.6, 0.25, 0.15.

  mitsuba-trilinear render scenes/blobs_tetrahedron.xml -o out/blobs_tetrahedron.exr -D iso=0.25
-->
<scene version="3.0.0">
    <default name="iso" value="0.6"/>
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

    <!-- the isosurface; object space [0, 1]^3 is the grid box -->
    <shape type="trilinear" id="blobs">
        <string name="filename" value="data/blobs_tetrahedron.npy"/>
        <float name="iso" value="$iso"/>
        <string name="normals" value="smooth"/>
        <transform name="to_world">
            <scale value="2"/>
            <translate value="-1, -1, -1"/>
        </transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.12"/>
            <rgb name="diffuse_reflectance" value="0.72, 0.24, 0.10"/>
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
