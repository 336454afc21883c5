<?xml version="1.0" encoding="utf-8"?>
<!--
  Colour by a second field: the outer surface of the MNI ICBM152 2009a T1
  brain (iso 75 on "mni152") coloured by the template's grey-matter
  probability (the data set "mni152_gm", probability x 255) through
  matplotlib's "viridis", vmin 0 to vmax 128 (probability 0 to 0.5): green
  to yellow on the gyri, where the surface runs on the cortex, blue in the
  sulci, where it bridges over fluid. Both data sets are files that nilearn
  ships, on one 1 mm grid; the texture gets the shape's to_world, so the
  field lies where the surface's data lie.

  pip install "mitsuba-trilinear[data]"
  mitsuba-trilinear render scenes/mri_brain_colormap.xml -o out/mri_brain_colormap.exr
-->
<scene version="3.0.0">
    <default name="brain_iso" value="75"/>
    <default name="cmap" value="viridis"/>
    <default name="vmin" value="0"/>
    <default name="vmax" value="128"/>
    <default name="spp" value="64"/>
    <default name="res" value="384"/>
    <default name="max_depth" value="6"/>

    <integrator type="iso_path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="28"/>
        <transform name="to_world">
            <lookat origin="4.2, 2.3, 4.8" target="0, -0.1, 0" up="0, 1, 0"/>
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

    <!-- as in mri_brain.xml: MNI millimetres, 1 unit = 80 mm, top up, the
         front towards the camera, the cerebellum's end on the floor -->
    <shape type="trilinear" id="cortex">
        <string name="dataset" value="mni152"/>
        <float name="iso" value="$brain_iso"/>
        <string name="normals" value="smooth"/>
        <transform name="to_world">
            <scale value="0.0125"/>
            <rotate x="1" angle="-90"/>
            <rotate y="1" angle="180"/>
            <translate value="0, -0.1125, 0.2125"/>
        </transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.3"/>
            <texture type="colormap" name="diffuse_reflectance" id="grey_matter">
                <string name="dataset" value="mni152_gm"/>
                <string name="cmap" value="$cmap"/>
                <float name="vmin" value="$vmin"/>
                <float name="vmax" value="$vmax"/>
                <transform name="to_world">
                    <scale value="0.0125"/>
                    <rotate x="1" angle="-90"/>
                    <rotate y="1" angle="180"/>
                    <translate value="0, -0.1125, 0.2125"/>
                </transform>
            </texture>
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
            <scale value="3"/>
            <rotate x="1" angle="90"/>
            <translate value="-1, 4, 1.5"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="3.2, 3.0, 2.7"/>
        </emitter>
    </shape>

    <emitter type="constant" id="sky">
        <rgb name="radiance" value="0.45, 0.50, 0.60"/>
    </emitter>
</scene>
