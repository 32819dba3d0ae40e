<?xml version="1.0" encoding="utf-8"?>
<!--
    The brick-wall demo: a normal-mapped Blinn-Phong wall under a point light.

    Python twin: mi_normalmap.scenes.brickwall_description() (tests/test_scenes.py keeps the
    two equal). Our `blinnphong` plugin must be registered before loading:

        import mi_normalmap, mitsuba as mi
        mi_normalmap.set_variant(); mi_normalmap.register()
        scene = mi.load_file("scenes/brickwall.xml", spp=64, width=512, height=512)

    Textures (relative to this file) come from `python -m mi_normalmap.maps scenes/textures`.
    Mitsuba's built-in `normalmap` reads +G along sh_frame.t, which on a rectangle points
    towards +v, i.e. image-down: hence the DirectX-convention normal map.
-->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="512"/>
    <default name="height" value="512"/>
    <!-- The map must be DirectX-convention here (see above); try the OpenGL one to see the
         failure: -D normal_map=textures/brick_normal_opengl.png -->
    <default name="normal_map" value="textures/brick_normal_directx.png"/>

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
        <bsdf type="normalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="$normal_map"/>
                <boolean name="raw" value="true"/>
                <string name="filter_type" value="bilinear"/>
                <string name="wrap_mode" value="repeat"/>
            </texture>
            <boolean name="flip_invalid_normals" value="true"/>
            <boolean name="use_shadowing_function" value="true"/>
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
