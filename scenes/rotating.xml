<?xml version="1.0" encoding="utf-8"?>
<!--
    The chapter's animated demo: the brick wall turned by $angle degrees about a tilted axis
    through its centre, seen by a camera at (0, 0, 3). Render a turn with
        mi-normalmap sweep scenes/rotating.xml -o out/rotating --param angle --values 15:375:12
    or judge every frame against the analytic reference with
        python -m mi_normalmap.chapter --sweep out/rotating
    The axis is (1, 1, 2)/sqrt(6) written out: Mitsuba's <rotate> does not normalise its axis.

    Python twin: mi_normalmap.chapter.rotating(angle); reference description:
    mi_normalmap.chapter.rotating_description(angle).
-->
<scene version="3.0.0">
    <default name="spp" value="32"/>
    <default name="width" value="128"/>
    <default name="height" value="128"/>
    <default name="angle" value="30"/>

    <integrator type="direct"/>

    <sensor type="perspective" id="camera">
        <float name="fov" value="45"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="10000"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3" target="0, 0, 0" up="0, 1, 0"/>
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
        <point name="position" value="0.5, 1, 1.2"/>
        <rgb name="intensity" value="3, 3, 3"/>
    </emitter>

    <shape type="rectangle" id="quad">
        <transform name="to_world">
            <rotate x="0.40824829" y="0.40824829" z="0.81649658" angle="$angle"/>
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
