<?xml version="1.0" encoding="utf-8"?>
<!--
    The brick wall lying on the ground (normal +y), normal-mapped right: the map's vectors are
    read in the surface's tangent frame (our `tangentnormalmap`, OpenGL map). Compare with
    ground_worldspace.xml, the chapter's mistake.

    Python twin: mi_normalmap.chapter.ground(); reference description (analytic image):
    mi_normalmap.chapter.ground_description().
-->
<scene version="3.0.0">
    <default name="spp" value="32"/>
    <default name="width" value="128"/>
    <default name="height" value="128"/>

    <integrator type="direct"/>

    <sensor type="perspective" id="camera">
        <float name="fov" value="45"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="10000"/>
        <transform name="to_world">
            <lookat origin="0, 2, 2.4" target="0, 0, 0.15" up="0, 1, 0"/>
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
        <point name="position" value="0.5, 1.3, 0.4"/>
        <rgb name="intensity" value="4, 4, 4"/>
    </emitter>

    <!-- The wall lying on the ground: rotated -90 degrees about x, normal +y; the texture's
         top row (v = 0) is the near edge (z = +1). -->
    <shape type="rectangle" id="quad">
        <transform name="to_world">
            <rotate x="1" y="0" z="0" angle="-90"/>
        </transform>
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
