<?xml version="1.0" encoding="utf-8"?>
<!-- The Sierpinski tetrahedron (the paper's Fig. 6) in the room of the
     Cornell box (scenes/cornell_box.xml: same sensor, film, BSDFs, light and
     walls; the two boxes replaced by the set). The set is the PLY named by
     $mesh, a unit-edge tetrahedron of scenes/sierpinski.py standing on y = 0
     (here scaled to edge 1.3, turned and set on the floor, lifted by 0.002 so
     that its base never coincides with the floor). Only level 4 is committed
     (scenes/sierpinski_4.ply); generate others with
         python scenes/sierpinski.py --level 6 --out out/sierpinski_6.ply
     and load them with
         mi.load_file("scenes/sierpinski.xml", mesh="/abs/path/sierpinski_6.ply", patches="65536")
     The transport sampler is $transport (default rand, as the paper's Fig. 6). -->
<scene version="3.0.0">
    <default name="transport" value="rand"/>
    <default name="mesh" value="sierpinski_4.ply"/>
    <default name="patches" value="16384"/>
    <default name="lines" value="256"/>
    <default name="spp" value="64"/>
    <default name="resx" value="256"/>
    <default name="resy" value="256"/>

    <integrator type="stochastic_iteration">
        <integer name="patches" value="$patches"/>
        <integer name="lines" value="$lines"/>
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
    <bsdf type="diffuse" id="stone">
        <rgb name="reflectance" value="0.75, 0.72, 0.55"/>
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

    <!-- ============================= Room ============================== -->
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

    <!-- ========================= Sierpinski set ======================== -->
    <shape type="ply" id="sierpinski">
        <string name="filename" value="$mesh"/>
        <boolean name="face_normals" value="true"/>
        <transform name="to_world">
            <scale value="1.3"/>
            <rotate y="1" angle="25"/>
            <translate x="0" y="-0.998" z="-0.1"/>
        </transform>
        <ref id="stone"/>
    </shape>
</scene>
