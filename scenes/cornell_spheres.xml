<?xml version="1.0" encoding="utf-8"?>
<!-- The classic Cornell box with a glass and a mirror sphere: scenes/cornell_box.xml
     (Mitsuba's mitsuba.cornell_box()) with its two boxes replaced by two
     spheres of radius 0.35 resting on the floor, a dielectric one (glass,
     interior IOR 1.5046 "bk7" against air, Mitsuba's dielectric defaults) at the
     front right and an ideal mirror (conductor with Mitsuba's default material "none":
     reflectance 1) at the back left.
     The glass sphere focuses the light onto the floor in front of it: the
     caustic the non-diffuse study (experiments/nondiffuse.py) measures on
     its own. Same sensor, film, light and walls as cornell_box.xml.
     mi.load_file("scenes/cornell_spheres.xml", resx="128", resy="128"). -->
<scene version="3.0.0">
    <default name="transport" value="pcg32"/>
    <default name="spp" value="64"/>
    <default name="resx" value="256"/>
    <default name="resy" value="256"/>

    <integrator type="stochastic_iteration">
        <sampler type="$transport"/>
    </integrator>

    <!-- ============================ Sensor ============================= -->
    <sensor type="perspective">
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100.0"/>
        <float name="focus_distance" value="1000"/>
        <float name="fov" value="39.3077"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3.90" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
        </film>
    </sensor>

    <!-- ============================= BSDFs ============================= -->
    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.885809, 0.698859, 0.666422"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.105421, 0.37798, 0.076425"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.570068, 0.0430135, 0.0443706"/>
    </bsdf>

    <!-- ============================= Light ============================= -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.23" y="0.19" z="0.19"/>
            <rotate x="1" angle="90"/>
            <translate x="0" y="0.99" z="0.01"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="18.387, 13.9873, 6.75357"/>
        </emitter>
    </shape>

    <!-- ============================= Shapes ============================ -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <translate x="0" y="-1" z="0"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <translate x="0" y="1" z="0"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <translate x="0" y="0" z="-1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="green-wall">
        <transform name="to_world">
            <rotate y="1" angle="-90"/>
            <translate x="1" y="0" z="0"/>
        </transform>
        <ref id="green"/>
    </shape>
    <shape type="rectangle" id="red-wall">
        <transform name="to_world">
            <rotate y="1" angle="90"/>
            <translate x="-1" y="0" z="0"/>
        </transform>
        <ref id="red"/>
    </shape>
    <shape type="sphere" id="glass-sphere">
        <point name="center" x="0.4" y="-0.65" z="0.3"/>
        <float name="radius" value="0.35"/>
        <bsdf type="dielectric"/>
    </shape>
    <shape type="sphere" id="mirror-sphere">
        <point name="center" x="-0.4" y="-0.65" z="-0.35"/>
        <float name="radius" value="0.35"/>
        <bsdf type="conductor"/>
    </shape>
</scene>
