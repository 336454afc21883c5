<?xml version="1.0" encoding="utf-8"?>
<!--
  A real CT scan: the stent graft that the visvis package ships
  (mitsuba_trilinear.data.scans "stent": 128 x 128 x 256 samples, unit spacing,
  values 0..2000 in steps of 62.5; the metal is above ~800). Its metal
  surface in gold, standing on the floor of the blob scenes
  (the same scene as mitsuba_trilinear.examples.demo.stent_scene()).

  pip install "mitsuba-trilinear[data]"
  mitsuba-trilinear render scenes/ct_stent.xml -o out/ct_stent.exr
-->
<scene version="3.0.0">
    <default name="iso" value="800"/>
    <default name="spp" value="128"/>
    <default name="res" value="384"/>
    <default name="max_depth" value="6"/>

    <integrator type="iso_path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="1.8, 0.7, 3.3" target="0, -0.15, 0" up="0, 1, 0"/>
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

    <!-- the scan records no placement, so object space [0, 1]^3 is the grid box:
         centred, scaled to its proportions (127 x 127 x 255 cells, 2 units tall),
         its z axis (feet to head) turned to world y, standing on the floor -->
    <shape type="trilinear" id="stent">
        <string name="dataset" value="stent"/>
        <float name="iso" value="$iso"/>
        <string name="normals" value="smooth"/>
        <transform name="to_world">
            <translate value="-0.5, -0.5, 0"/>
            <scale value="0.996078431372549, 0.996078431372549, 2"/>
            <rotate x="1" angle="-90"/>
            <translate value="0, -1, 0"/>
        </transform>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.2"/>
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
