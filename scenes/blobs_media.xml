<?xml version="1.0" encoding="utf-8"?>
<!--
  Media bounded by an isosurface: the eight blobs of blobs_cube.xml as glass
  filled with a scattering medium whose density is the same volume
  (data/blobs_cube.npy, read by the trilinear shape and by the gridvolume,
  both with placement unit and the same to_world, so the density lines up
  with the isosurface).

  Lit by a large soft light and a bright sky: emitter samples cannot pass
  the glass, so inside it light arrives only along refracted paths that
  happen to reach an emitter; a small bright light would leave the medium
  speckled. docs/blobs_media.png is this scene at its defaults (320^2, 96 spp):

  mitsuba-trilinear render scenes/blobs_media.xml -o out/blobs_media.exr
-->
<scene version="3.0.0">
    <default name="iso" value="0.25"/>
    <default name="spp" value="96"/>
    <default name="res" value="320"/>

    <integrator type="volpath">  <!-- becomes iso_volpath -->
        <integer name="max_depth" value="24"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="36"/>
        <transform name="to_world">
            <lookat origin="3, 2.2, 4.2" target="0, -0.25, 0" up="0, 1, 0"/>
        </transform>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
        </film>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
    </sensor>

    <shape type="trilinear" id="blobs">
        <string name="filename" value="data/blobs_cube.npy"/>
        <float name="iso" value="$iso"/>
        <transform name="to_world">
            <scale value="2"/>
            <translate value="-1, -1, -1"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
        </bsdf>
        <medium type="heterogeneous" name="interior">
            <rgb name="albedo" value="0.9, 0.65, 0.35"/>
            <float name="scale" value="12"/>
            <volume type="gridvolume" name="sigma_t">
                <string name="filename" value="data/blobs_cube.npy"/>
                <transform name="to_world">
                    <scale value="2"/>
                    <translate value="-1, -1, -1"/>
                </transform>
            </volume>
            <phase type="hg">
                <float name="g" value="0.4"/>
            </phase>
        </medium>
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
            <scale value="4"/>
            <rotate x="1" angle="90"/>
            <translate value="-1, 4, 1.5"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="2.0, 1.85, 1.65"/>
        </emitter>
    </shape>

    <emitter type="constant" id="sky">
        <rgb name="radiance" value="0.55, 0.65, 0.8"/>
    </emitter>
</scene>
