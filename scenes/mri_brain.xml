<?xml version="1.0" encoding="utf-8"?>
<!--
  A real MRI template: the MNI ICBM152 2009a T1 average brain that nilearn
  ships (197 x 233 x 189 samples, 1 mm, brain only, values 0..255). Two
  trilinear shapes on the same data set (one copy of the samples): the outer
  surface of the brain (iso 75) in clear glass over the white matter
  (iso 180), opaque; iso_path follows the light through the glass.

  pip install "mitsuba-trilinear[data]"
  mitsuba-trilinear render scenes/mri_brain.xml -o out/mri_brain.exr
-->
<scene version="3.0.0">
    <default name="brain_iso" value="75"/>
    <default name="white_iso" value="180"/>
    <default name="spp" value="128"/>
    <default name="res" value="384"/>
    <default name="max_depth" value="12"/>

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

    <!-- NIfTI data place themselves (placement "volume"): object space is the
         template's MNI millimetres (x to the right, y to the front, z up).
         1 unit = 80 mm; top up, front towards the camera, the lowest brain
         sample (z = -72 mm, the cerebellum's end) on the floor. -->
    <shape type="trilinear" id="cortex">
        <string name="dataset" value="mni152"/>
        <float name="iso" value="$brain_iso"/>
        <string name="normals" value="smooth"/>
        <!-- cut away the front of the glass (y > 20 mm): bare white matter there -->
        <point name="clip_point" value="0, 20, 0"/>
        <vector name="clip_normal" value="0, 1, 0"/>
        <transform name="to_world">
            <scale value="0.0125"/>
            <rotate x="1" angle="-90"/>
            <rotate y="1" angle="180"/>
            <translate value="0, -0.1125, 0.2125"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
            <rgb name="specular_transmittance" value="0.80, 0.90, 1.0"/>
        </bsdf>
    </shape>

    <shape type="trilinear" id="white_matter">
        <string name="dataset" value="mni152"/>
        <float name="iso" value="$white_iso"/>
        <string name="normals" value="smooth"/>
        <transform name="to_world">
            <scale value="0.0125"/>
            <rotate x="1" angle="-90"/>
            <rotate y="1" angle="180"/>
            <translate value="0, -0.1125, 0.2125"/>
        </transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.25"/>
            <rgb name="diffuse_reflectance" value="0.85, 0.78, 0.62"/>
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

    <!-- large and soft: the white matter is lit only through the glass -->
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
