<?xml version="1.0" encoding="utf-8"?>
<!--
    A plane whose right half has mirrored UVs (the idea of Khronos' NormalTangentMirrorTest):
    the right half shows the left half's bricks mirrored about x = 0, and camera and light sit
    on that mirror plane. With our `tangentnormalmap` (the UV handedness from the mesh's
    MikkTSpace `vertex_tsign`, or per face with -D tangents=face) the picture is
    mirror-symmetric; mirrored_builtin.xml shows Mitsuba's `normalmap` inverting the right
    half's relief.

    Mesh: python -m mi_normalmap.chapter --meshes scenes/meshes
    Python twin: mi_normalmap.chapter.mirrored(tangents=...).
-->
<scene version="3.0.0">
    <default name="spp" value="32"/>
    <default name="width" value="128"/>
    <default name="height" value="128"/>
    <default name="tangents" value="auto"/>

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
        <bsdf type="tangentnormalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="textures/brick_normal_opengl.png"/>
                <boolean name="raw" value="true"/>
                <string name="filter_type" value="bilinear"/>
                <string name="wrap_mode" value="repeat"/>
            </texture>
            <string name="convention" value="opengl"/>
            <string name="tangents" value="$tangents"/>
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
