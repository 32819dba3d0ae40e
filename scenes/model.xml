<?xml version="1.0" encoding="utf-8"?>
<!--
    barrel.obj converted by mi_normalmap.assets.obj.write_scene_xml
    (`mi-normalmap convert`): meshes with MikkTSpace tangents in the PLY files,
    our blinnphong inside tangentnormalmap (OpenGL-convention normal maps).
    Register our plugins before loading (mi_normalmap.register()).
-->
<scene version="3.0.0">
    <default name="spp" value="16" />
    <default name="width" value="256" />
    <default name="height" value="256" />
    <integrator type="direct" id="integrator" />
    <sensor type="perspective" id="camera">
        <float name="fov" value="35.0" />
        <string name="fov_axis" value="smaller" />
        <float name="near_clip" value="0.01" />
        <float name="far_clip" value="10000.0" />
        <transform name="to_world">
            <lookat origin="0.0, 1.9170735725504287, 2.9581956243359753" target="0.0, 0.6000000238418579, 0.0" up="0.0, 1.0, 0.0" />
        </transform>
        <sampler type="independent" name="sampler">
            <integer name="sample_count" value="$spp" />
            <integer name="seed" value="0" />
        </sampler>
        <film type="hdrfilm" name="film">
            <integer name="width" value="$width" />
            <integer name="height" value="$height" />
            <string name="pixel_format" value="rgb" />
            <string name="component_format" value="float32" />
            <rfilter type="box" name="rfilter" />
        </film>
    </sensor>
    <emitter type="point" id="light">
        <point name="position" value="-1.6962263144258498, 2.9130359071498346, 2.6214406677490407" />
        <rgb name="intensity" value="37.74817470437387, 37.74817470437387, 37.74817470437387" />
    </emitter>
    <shape type="ply" id="wood">
        <string name="filename" value="models/model_wood.ply" />
        <bsdf type="tangentnormalmap" name="bsdf">
            <texture type="bitmap" name="normalmap">
                <string name="filename" value="models/barrel_wood_normal.png" />
                <boolean name="raw" value="true" />
                <string name="filter_type" value="bilinear" />
                <string name="wrap_mode" value="repeat" />
            </texture>
            <string name="convention" value="opengl" />
            <float name="strength" value="1.0" />
            <string name="tangents" value="auto" />
            <bsdf type="blinnphong" name="bsdf">
                <texture type="bitmap" name="diffuse_reflectance">
                    <string name="filename" value="models/barrel_wood_diffuse.png" />
                    <boolean name="raw" value="false" />
                    <string name="filter_type" value="bilinear" />
                    <string name="wrap_mode" value="repeat" />
                </texture>
                <texture type="bitmap" name="specular_reflectance">
                    <string name="filename" value="models/barrel_wood_specular.png" />
                    <boolean name="raw" value="true" />
                    <string name="filter_type" value="bilinear" />
                    <string name="wrap_mode" value="repeat" />
                </texture>
                <float name="exponent" value="48.0" />
            </bsdf>
        </bsdf>
    </shape>
    <shape type="ply" id="lid">
        <string name="filename" value="models/model_lid.ply" />
        <bsdf type="tangentnormalmap" name="bsdf">
            <texture type="bitmap" name="normalmap">
                <string name="filename" value="models/barrel_lid_normal.png" />
                <boolean name="raw" value="true" />
                <string name="filter_type" value="bilinear" />
                <string name="wrap_mode" value="repeat" />
            </texture>
            <string name="convention" value="opengl" />
            <float name="strength" value="0.8" />
            <string name="tangents" value="auto" />
            <bsdf type="blinnphong" name="bsdf">
                <texture type="bitmap" name="diffuse_reflectance">
                    <string name="filename" value="models/barrel_lid_diffuse.png" />
                    <boolean name="raw" value="false" />
                    <string name="filter_type" value="bilinear" />
                    <string name="wrap_mode" value="repeat" />
                </texture>
                <rgb name="specular_reflectance" value="0.04, 0.04, 0.04" />
                <float name="exponent" value="24.0" />
            </bsdf>
        </bsdf>
    </shape>
</scene>
