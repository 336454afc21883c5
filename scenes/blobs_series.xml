<?xml version="1.0" encoding="utf-8"?>
<!--
  A time series: four exponential blobs drawing together, turning a quarter turn
  about +y and merging into one body over 20 frames.

  data/blobs_merge/frame_00.npy ... frame_19.npy (32^3 float16, [z, y, x]) are
  mitsuba_trilinear.data.blobs_merging(32, 20), sampled on [-1, 1]^3 like the
  paper's blobs, so the grid box is placed there. The glob pattern in
  "filename" makes the shape a series (frames in natural order); "frame" picks
  the one shown (scene parameter blobs.frame).

  mitsuba-trilinear render scenes/blobs_series.xml -o out/series_07.exr -D frame=7
  (every frame: the animate command with its time-series option, see scenes/README.md)
-->
<scene version="3.0.0">
    <default name="iso" value="0.25"/>
    <default name="frame" value="0"/>
    <default name="spp" value="32"/>
    <default name="res" value="256"/>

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
        <string name="filename" value="data/blobs_merge/frame_*.npy"/>
        <integer name="frame" value="$frame"/>
        <float name="iso" value="$iso"/>
        <string name="normals" value="smooth"/>
        <transform name="to_world">
            <scale value="2"/>
            <translate value="-1, -1, -1"/>
        </transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.12"/>
            <rgb name="diffuse_reflectance" value="0.16, 0.42, 0.72"/>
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
