<?xml version="1.0" encoding="utf-8"?>
<!--
    The brick-wall demo (brickwall.xml) with our `tangentnormalmap` instead of Mitsuba's
    built-in `normalmap`, and the OpenGL-convention map (convention="opengl") instead of the
    DirectX one. Both read the relief the same way: our plugin takes the OpenGL map's +G
    towards the image's top row; the built-in takes +G along sh_frame.t, image-down on a
    rectangle (UV handedness h = +1), which is where a DirectX map's +G points. So the two
    scenes render the same image (tests/test_chapter_scenes.py).

    Python twin: mi_normalmap.chapter.brickwall_tangent(). Register our plugins first
    (mi_normalmap.register(), or render with `mi-normalmap render`).
-->
<scene version="3.0.0">
    <default name="spp" value="32"/>
    <default name="width" value="128"/>
    <default name="height" value="128"/>

    <integrator type="direct"/>

    <sensor type="perspective" id="camera">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="10000"/>
        <transform name="to_world">
            <lookat origin="0, 0, 2.6" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
            <integer name="seed" value="0"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="point" id="light">
        <point name="position" value="0.9, 1.1, 1.4"/>
        <rgb name="intensity" value="6, 6, 6"/>
    </emitter>

    <!-- The rectangle as it is: [-1, 1]^2 in the xy plane, facing +z. -->
    <shape type="rectangle" id="quad">
        <bsdf type="tangentnormalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="textures/brick_normal_opengl.png"/>
                <boolean name="raw" value="true"/>
                <string name="filter_type" value="bilinear"/>
                <string name="wrap_mode" value="repeat"/>
            </texture>
            <string name="convention" value="opengl"/>
                    <bsdf type="blinnphong">
                <texture name="diffuse_reflectance" type="bitmap">
                    <string name="filename" value="textures/brick_diffuse.png"/>
                    <boolean name="raw" value="false"/>
                    <string name="filter_type" value="bilinear"/>
                    <string name="wrap_mode" value="repeat"/>
                </texture>
                <rgb name="specular_reflectance" value="0.1, 0.1, 0.1"/>
                <float name="exponent" value="32"/>
            </bsdf>
        </bsdf>
    </shape>
</scene>
