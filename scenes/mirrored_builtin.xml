<?xml version="1.0" encoding="utf-8"?>
<!--
    mirrored.xml with Mitsuba's built-in `normalmap`: it ignores the UV handedness, so on the
    mirrored (right) half the map's green is read upside down and the bricks' relief is
    inverted (their top bevels dark instead of lit). The left half (h = -1, where the built-in
    reads an OpenGL map right) matches mirrored.xml.

    Python twin: mi_normalmap.chapter.mirrored(plugin="normalmap").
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
            <lookat origin="0, 0, 3.2" target="0, 0, 0" up="0, 1, 0"/>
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
        <point name="position" value="0, 0.9, 1.2"/>
        <rgb name="intensity" value="3, 3, 3"/>
    </emitter>

    <!-- [-1, 1]^2 facing +z; the right half's u runs right to left (mirrored UVs). -->
    <shape type="ply" id="mesh">
        <string name="filename" value="meshes/mirrored_plane.ply"/>
        <bsdf type="normalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="textures/brick_normal_opengl.png"/>
                <boolean name="raw" value="true"/>
                <string name="filter_type" value="bilinear"/>
                <string name="wrap_mode" value="repeat"/>
            </texture>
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
