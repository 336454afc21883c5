<?xml version="1.0" encoding="utf-8"?>
<!--
  A real MRI scan: Colin Holmes' T1-weighted head ("ch2", 181 x 217 x 181
  samples, 1 mm) as Debian's mricron-data ships it. The tissue above iso 40
  on ch2 (skin, scalp, and a film over the brain) is clear glass (refractive
  index 1.33), cut open above the left eye; inside it the brain (iso 70 on
  ch2bet, the same scan with skull and scalp removed) is opaque. Two
  trilinear shapes, two data sets on one grid; iso_path follows the light
  through the glass (max_depth 16: a ray crosses several glass surfaces).

  apt-get install mricron-data && pip install "mitsuba-trilinear[nifti]"
  mitsuba-trilinear render scenes/mri_head.xml -o out/mri_head.exr
-->
<scene version="3.0.0">
    <default name="skin_iso" value="40"/>
    <default name="brain_iso" value="70"/>
    <default name="spp" value="256"/>
    <default name="res" value="384"/>
    <default name="max_depth" value="16"/>

    <integrator type="iso_path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="28"/>
        <transform name="to_world">
            <lookat origin="2.9, 1.65, 5.8" target="0, 0, 0" up="0, 1, 0"/>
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

    <!-- NIfTI data place themselves (placement "volume"): object space is the
         scan's RAS millimetres (x to the right ear, y to the nose, z to the
         crown). 1 unit = 90 mm; crown up, nose towards the camera, the lowest
         slice (z = -71 mm) on the floor. Both shapes share this transform. -->
    <shape type="trilinear" id="skin">
        <string name="dataset" value="ch2"/>
        <float name="iso" value="$skin_iso"/>
        <string name="normals" value="smooth"/>
        <!-- cut away the box above the left eye (object space, mm) -->
        <point name="clip_min" value="-100, -10, 15"/>
        <point name="clip_max" value="0, 100, 120"/>
        <transform name="to_world">
            <scale value="0.0111111111"/>
            <rotate x="1" angle="-90"/>
            <rotate y="1" angle="180"/>
            <translate value="0, -0.211111111, 0.188888889"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
        </bsdf>
    </shape>

    <shape type="trilinear" id="brain">
        <string name="dataset" value="ch2bet"/>
        <float name="iso" value="$brain_iso"/>
        <string name="normals" value="smooth"/>
        <transform name="to_world">
            <scale value="0.0111111111"/>
            <rotate x="1" angle="-90"/>
            <rotate y="1" angle="180"/>
            <translate value="0, -0.211111111, 0.188888889"/>
        </transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.3"/>
            <rgb name="diffuse_reflectance" value="0.80, 0.45, 0.45"/>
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

    <!-- a large, soft light: light reaches the brain only through the glass
         (shadow rays stop at it), so a small one would leave fireflies -->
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
