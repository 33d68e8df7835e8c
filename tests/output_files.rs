//! Output files: VTU frames round-trip exactly, PVD collections stay valid, the timing tree
//! nests and counts, plots are written.

use mphflow::output::{
    plot_series, read_frame, read_pvtu, read_vtu, write_pvtu, write_vtu, FieldData, PointField,
    PvdWriter, Timings, VtuWriter,
};
use quick_xml::events::Event;
use std::io::ErrorKind;
use std::time::Duration;

/// (element name, attributes) of every start/empty element in `xml`.
fn elements(xml: &str) -> Vec<(String, Vec<(String, String)>)> {
    let mut reader = quick_xml::Reader::from_str(xml);
    let mut out = Vec::new();
    loop {
        match reader.read_event().expect("well-formed XML") {
            Event::Start(e) | Event::Empty(e) => {
                let attrs = e
                    .attributes()
                    .map(|a| {
                        let a = a.unwrap();
                        (
                            String::from_utf8(a.key.as_ref().to_vec()).unwrap(),
                            a.unescape_value().unwrap().into_owned(),
                        )
                    })
                    .collect();
                out.push((
                    String::from_utf8(e.name().as_ref().to_vec()).unwrap(),
                    attrs,
                ));
            }
            Event::Eof => break,
            _ => {}
        }
    }
    out
}

fn attr<'a>(attrs: &'a [(String, String)], key: &str) -> Option<&'a str> {
    attrs
        .iter()
        .find(|(k, _)| k == key)
        .map(|(_, v)| v.as_str())
}

#[test]
fn vtu_2d_frame_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frame_2d.vtu");
    let n = 7;
    let points: Vec<[f64; 3]> = (0..n)
        .map(|i| [0.1 * i as f64, -1.0 / (i as f64 + 3.0), 0.0])
        .collect();
    let velocity: Vec<f64> = (0..3 * n).map(|k| (k as f64).sin() * 1e-3).collect();
    let phase: Vec<i32> = (0..n as i32).map(|i| i % 3 - 1).collect();
    // Values that text formats tend to mangle.
    let pressure = [
        f64::MIN_POSITIVE,
        -0.0,
        1e300,
        f64::EPSILON,
        -123.456,
        f64::NAN,
        f64::INFINITY,
    ];
    write_vtu(
        &path,
        &points,
        &[
            PointField::f64("velocity", 3, &velocity),
            PointField::i32("phase", 1, &phase),
            PointField::f64("pressure", 1, &pressure),
        ],
    )
    .unwrap();

    let data = read_vtu(&path).unwrap();
    assert_eq!(data.points, points);
    assert_eq!(data.connectivity, (0..n as i64).collect::<Vec<_>>());
    assert_eq!(data.offsets, (1..=n as i64).collect::<Vec<_>>());
    assert_eq!(data.types, vec![1u8; n]);
    let names: Vec<_> = data.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["velocity", "phase", "pressure"]);
    let v = data.field("velocity").unwrap();
    assert_eq!(v.components, 3);
    assert_eq!(v.values, FieldData::F64(velocity));
    let p = data.field("phase").unwrap();
    assert_eq!((p.components, &p.values), (1, &FieldData::I32(phase)));
    let FieldData::F64(got) = &data.field("pressure").unwrap().values else {
        panic!("pressure should be Float64");
    };
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(got), bits(&pressure), "bit-exact, NaN and -0 included");
    // No temporary file is left next to the frame.
    let files: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(files.len(), 1);
}

/// A parallel frame (issue 17): two pieces of 3 and 4 points under one `.pvtu` index read back
/// as one frame of 7 points, in piece order, with the cells renumbered; the index declares what
/// VTK's `PUnstructuredGrid` reader needs; a missing piece or array is an error naming it.
#[test]
fn pvtu_frame_joins_its_pieces_in_order() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("frame_000010")).unwrap();
    let points: Vec<[f64; 3]> = (0..7).map(|i| [i as f64, 0.5 * i as f64, 0.0]).collect();
    let velocity: Vec<f64> = (0..21).map(|k| k as f64 * 0.25 - 1.0).collect();
    let rank: Vec<i32> = vec![0, 0, 0, 1, 1, 1, 1];
    let mut sources = vec![];
    for (n, (lo, hi)) in [(0, 3), (3, 7)].into_iter().enumerate() {
        let source = format!("frame_000010/piece_{n}.vtu");
        write_vtu(
            &dir.path().join(&source),
            &points[lo..hi],
            &[
                PointField::f64("velocity", 3, &velocity[3 * lo..3 * hi]),
                PointField::i32("rank", 1, &rank[lo..hi]),
            ],
        )
        .unwrap();
        sources.push(source);
    }
    let index = dir.path().join("frame_000010.pvtu");
    let declared = [
        PointField::f64("velocity", 3, &[]),
        PointField::i32("rank", 1, &[]),
    ];
    write_pvtu(&index, &sources, &declared).unwrap();
    let data = read_pvtu(&index).unwrap();
    assert_eq!(data.points, points);
    assert_eq!(data.connectivity, (0..7).collect::<Vec<i64>>());
    assert_eq!(data.offsets, (1..=7).collect::<Vec<i64>>());
    assert_eq!(data.types, vec![1u8; 7]);
    assert_eq!(
        data.field("velocity").unwrap().values,
        FieldData::F64(velocity)
    );
    assert_eq!(data.field("rank").unwrap().values, FieldData::I32(rank));
    assert_eq!(
        read_frame(&index).unwrap(),
        data,
        "read_frame dispatches on .pvtu"
    );
    let xml = std::fs::read_to_string(&index).unwrap();
    let els = elements(&xml);
    let root = &els[0];
    assert_eq!(attr(&root.1, "type"), Some("PUnstructuredGrid"));
    assert_eq!(attr(&root.1, "byte_order"), Some("LittleEndian"));
    let names: Vec<&str> = els.iter().map(|e| e.0.as_str()).collect();
    for needed in [
        "PUnstructuredGrid",
        "PPointData",
        "PPoints",
        "PDataArray",
        "Piece",
    ] {
        assert!(names.contains(&needed), "{needed} missing from {names:?}");
    }
    let pieces: Vec<&str> = els
        .iter()
        .filter(|e| e.0 == "Piece")
        .filter_map(|e| attr(&e.1, "Source"))
        .collect();
    assert_eq!(pieces, sources);
    // a piece gone: the error names it
    std::fs::remove_file(dir.path().join(&sources[1])).unwrap();
    let err = read_pvtu(&index).unwrap_err().to_string();
    assert!(
        err.contains("piece 1") && err.contains("piece_1.vtu"),
        "{err}"
    );
    // a piece without a declared array: named too
    write_vtu(
        &dir.path().join(&sources[1]),
        &points[3..],
        &[PointField::f64("velocity", 3, &[0.0; 12])],
    )
    .unwrap();
    let err = read_pvtu(&index).unwrap_err().to_string();
    assert!(err.contains("no array rank"), "{err}");
    // a .vtu is not an index
    let err = read_pvtu(&dir.path().join(&sources[0]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("not a PUnstructuredGrid"), "{err}");
    assert!(write_pvtu(&index, &[], &declared).is_err(), "no pieces");
}

#[test]
fn vtu_3d_frame_declares_what_vtk_needs() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frame_3d.vtu");
    let points = [[1.0, 2.0, 3.0], [-4.5, 0.25, 1e-9], [7.0, 8.0, -9.0]];
    let force = [0.5, -0.5, 1.5, 2.0, 3.0, 4.0, -1e-12, 0.0, 1e12];
    let id = [10, -20, i32::MAX];
    let mut writer = VtuWriter::new();
    // Writing twice with one writer reuses buffers and must give identical files.
    let fields = [
        PointField::f64("force", 3, &force),
        PointField::i32("id", 1, &id),
    ];
    writer.write(&path, &points, &fields).unwrap();
    let first = std::fs::read(&path).unwrap();
    writer.write(&path, &points, &fields).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), first);

    let data = read_vtu(&path).unwrap();
    assert_eq!(data.points, points);
    assert_eq!(
        data.field("force").unwrap().values,
        FieldData::F64(force.to_vec())
    );
    assert_eq!(
        data.field("id").unwrap().values,
        FieldData::I32(id.to_vec())
    );

    let xml = String::from_utf8(first).unwrap();
    let els = elements(&xml);
    let (name, root) = &els[0];
    assert_eq!(name, "VTKFile");
    assert_eq!(attr(root, "type"), Some("UnstructuredGrid"));
    assert_eq!(attr(root, "byte_order"), Some("LittleEndian"));
    assert_eq!(attr(root, "header_type"), Some("UInt64"));
    let piece = &els.iter().find(|(n, _)| n == "Piece").unwrap().1;
    assert_eq!(attr(piece, "NumberOfPoints"), Some("3"));
    assert_eq!(attr(piece, "NumberOfCells"), Some("3"));
    let arrays: Vec<_> = els.iter().filter(|(n, _)| n == "DataArray").collect();
    assert_eq!(arrays.len(), 6, "points, 3 cell arrays, 2 fields");
    assert!(arrays
        .iter()
        .all(|(_, a)| attr(a, "format") == Some("binary")));
    let by_name = |want: &str| {
        arrays
            .iter()
            .find(|(_, a)| attr(a, "Name") == Some(want))
            .map(|(_, a)| a)
            .unwrap()
    };
    assert_eq!(attr(by_name("types"), "type"), Some("UInt8"));
    assert_eq!(attr(by_name("force"), "NumberOfComponents"), Some("3"));
    assert_eq!(attr(by_name("id"), "type"), Some("Int32"));
    assert_eq!(
        attr(arrays[0].1.as_slice(), "NumberOfComponents"),
        Some("3")
    );
}

#[test]
fn vtu_empty_frame_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.vtu");
    write_vtu(&path, &[], &[PointField::f64("p", 1, &[])]).unwrap();
    let data = read_vtu(&path).unwrap();
    assert!(data.points.is_empty() && data.types.is_empty());
    assert_eq!(data.field("p").unwrap().values, FieldData::F64(vec![]));
}

#[test]
fn vtu_length_mismatch_names_the_field_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.vtu");
    let points = [[0.0; 3]; 4];
    let ok = [1.0; 4];
    let short = [1.0; 11];
    let err = write_vtu(
        &path,
        &points,
        &[
            PointField::f64("density", 1, &ok),
            PointField::f64("velocity", 3, &short),
        ],
    )
    .unwrap_err();
    assert_eq!(err.kind(), ErrorKind::InvalidInput);
    let msg = err.to_string();
    assert!(msg.contains("velocity") && msg.contains("11"), "{msg}");
    assert!(!msg.contains("density"), "{msg}");
    let err = write_vtu(&path, &points, &[PointField::i32("", 1, &[0; 4])]).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::InvalidInput);
    let err = write_vtu(&path, &points, &[PointField::i32("zero", 0, &[])]).unwrap_err();
    assert!(err.to_string().contains("zero"));
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn read_vtu_rejects_garbage() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.vtu");
    std::fs::write(&path, "<VTKFile type=\"PolyData\"></VTKFile>").unwrap();
    assert_eq!(read_vtu(&path).unwrap_err().kind(), ErrorKind::InvalidData);
    std::fs::write(&path, "not xml <<<").unwrap();
    assert!(read_vtu(&path).is_err());
    // A truncated array: header says 16 bytes, 8 given.
    let xml = r#"<VTKFile type="UnstructuredGrid" header_type="UInt64"><UnstructuredGrid>
        <Piece NumberOfPoints="1" NumberOfCells="0"><Points>
        <DataArray type="Float64" NumberOfComponents="3" format="binary">EAAAAAAAAAAAAAAAAADwPw==</DataArray>
        </Points></Piece></UnstructuredGrid></VTKFile>"#;
    std::fs::write(&path, xml).unwrap();
    assert_eq!(read_vtu(&path).unwrap_err().kind(), ErrorKind::InvalidData);
}

/// A file laid out as VTK's own writer does it: UInt32 headers, `InformationKey` children inside
/// a DataArray, PointData before Points, ascii and binary arrays mixed.
#[test]
fn read_vtu_reads_vtk_writer_layout() {
    use base64::Engine as _;
    let b64 = |raw: &[u8]| {
        let mut v = (raw.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(raw);
        base64::engine::general_purpose::STANDARD.encode(v)
    };
    let f64s = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let pts = [0.5, 1.5, 0.0, -2.0, 3.25, 0.0];
    let xml = format!(
        r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian" header_type="UInt32"{compressor}>
  <UnstructuredGrid><Piece NumberOfPoints="2" NumberOfCells="2">
    <PointData>
      <DataArray type="Float64" Name="p" format="binary" RangeMin="1" RangeMax="2">
        {p}
        <InformationKey name="L2_NORM_RANGE" location="vtkDataArray" length="2">
          <Value index="0">1</Value><Value index="1">2</Value>
        </InformationKey>
      </DataArray>
      <DataArray type="Int32" Name="tag" format="ascii">-3 4</DataArray>
    </PointData>
    <Points><DataArray type="Float32" Name="Points" NumberOfComponents="3" format="ascii">{pts}</DataArray></Points>
    <Cells>
      <DataArray type="Int64" Name="connectivity" format="ascii">0 1</DataArray>
      <DataArray type="Int64" Name="offsets" format="ascii">1 2</DataArray>
      <DataArray type="UInt8" Name="types" format="binary">{types}</DataArray>
    </Cells>
  </Piece></UnstructuredGrid>
</VTKFile>"#,
        p = b64(&f64s(&[1.0, 2.0])),
        pts = "0.5 1.5 0 -2 3.25 0",
        types = b64(&[1, 1]),
        compressor = "{compressor}",
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vtk_layout.vtu");
    std::fs::write(&path, xml.replace("{compressor}", "")).unwrap();
    let data = read_vtu(&path).unwrap();
    assert_eq!(
        data.points,
        [[pts[0], pts[1], pts[2]], [pts[3], pts[4], pts[5]]]
    );
    assert_eq!(
        data.field("p").unwrap().values,
        FieldData::F64(vec![1.0, 2.0])
    );
    assert_eq!(
        data.field("tag").unwrap().values,
        FieldData::I32(vec![-3, 4])
    );
    assert_eq!((data.offsets, data.types), (vec![1, 2], vec![1, 1]));
    // Compressed binary arrays are refused with a clear error, not misread.
    let zlib = xml.replace("{compressor}", r#" compressor="vtkZLibDataCompressor""#);
    std::fs::write(&path, zlib).unwrap();
    let err = read_vtu(&path).unwrap_err();
    assert!(err.to_string().contains("compressed"), "{err}");
}

#[test]
fn pvd_lists_frames_in_order_after_each_add() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.pvd");
    let mut pvd = PvdWriter::new(&path).unwrap();
    let empty = std::fs::read_to_string(&path).unwrap();
    assert!(elements(&empty).iter().all(|(n, _)| n != "DataSet"));

    let frames = [
        (0.0, "frames/f_0000.vtu"),
        (0.05, "frames/f_0001.vtu"),
        (1e-7 + 0.1, "frames/f&<2>.vtu"),
    ];
    for (k, (t, f)) in frames.iter().enumerate() {
        pvd.add(*t, f).unwrap();
        let xml = std::fs::read_to_string(&path).unwrap();
        let els = elements(&xml);
        assert_eq!(attr(&els[0].1, "type"), Some("Collection"));
        let sets: Vec<_> = els.iter().filter(|(n, _)| n == "DataSet").collect();
        assert_eq!(sets.len(), k + 1, "always valid, one DataSet per add");
    }
    let xml = std::fs::read_to_string(&path).unwrap();
    let sets: Vec<(f64, String)> = elements(&xml)
        .into_iter()
        .filter(|(n, _)| n == "DataSet")
        .map(|(_, a)| {
            (
                attr(&a, "timestep").unwrap().parse().unwrap(),
                attr(&a, "file").unwrap().to_string(),
            )
        })
        .collect();
    let want: Vec<(f64, String)> = frames.iter().map(|(t, f)| (*t, f.to_string())).collect();
    assert_eq!(sets, want, "times parse back exactly, names unescaped");

    assert_eq!(
        pvd.add(f64::NAN, "x.vtu").unwrap_err().kind(),
        ErrorKind::InvalidInput
    );
    assert_eq!(pvd.entries().len(), 3);
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no temporary files"
    );
}

#[test]
fn timing_tree_nests_counts_and_shares() {
    let ms = Duration::from_millis;
    let mut t = Timings::new();
    t.add("run", ms(10_000));
    for _ in 0..4 {
        t.add("run/step/neighbour_search", ms(500));
        t.add("run/step/solve", ms(1500));
        t.add("run/step", ms(2500));
    }
    t.add("run/output", ms(1000));
    t.add("setup", ms(0));

    assert_eq!(t.total("run/step"), ms(10_000));
    assert_eq!(t.total("run/step/solve"), ms(6000));
    assert_eq!(t.calls("run/step/neighbour_search"), 4);
    assert_eq!(t.calls("run"), 1);
    assert_eq!(t.calls("missing/path"), 0);
    assert_eq!(t.total("missing"), Duration::ZERO);

    let report = t.report();
    let lines: Vec<&str> = report.lines().collect();
    assert_eq!(lines.len(), 6, "{report}");
    // Insertion order, two spaces of indent per level.
    let names: Vec<(usize, &str)> = lines
        .iter()
        .map(|l| {
            let name = l.split_whitespace().next().unwrap();
            (l.find(name).unwrap(), name)
        })
        .collect();
    assert_eq!(
        names,
        [
            (0, "run"),
            (2, "step"),
            (4, "neighbour_search"),
            (4, "solve"),
            (2, "output"),
            (0, "setup"),
        ]
    );
    // Columns: seconds, "s", share, "%", calls, "call(s)".
    let cols = |i: usize| -> Vec<&str> { lines[i].split_whitespace().skip(1).collect() };
    assert_eq!(cols(0), ["10.000", "s", "100.0", "%", "1", "call"]);
    assert_eq!(cols(1), ["10.000", "s", "100.0", "%", "4", "calls"]);
    assert_eq!(cols(2), ["2.000", "s", "20.0", "%", "4", "calls"]);
    assert_eq!(cols(3), ["6.000", "s", "60.0", "%", "4", "calls"]);
    assert_eq!(cols(4), ["1.000", "s", "10.0", "%", "1", "call"]);
    assert_eq!(cols(5), ["0.000", "s", "0.0", "%", "1", "call"]);
    // Children of step account for 80 % of it; those of run for 110 % (step is busy + output).
    let share = |i: usize| cols(i)[2].parse::<f64>().unwrap();
    assert!((share(2) + share(3) - 80.0).abs() < 1e-9);

    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("timings.txt");
    t.write(&file).unwrap();
    assert_eq!(std::fs::read_to_string(&file).unwrap(), report);
}

#[test]
fn timing_parent_without_own_time_shows_dash() {
    let mut t = Timings::new();
    t.add("step/a", Duration::from_millis(30));
    t.add("step/b", Duration::from_millis(10));
    let r = t.report();
    let lines: Vec<&str> = r.lines().collect();
    assert!(
        lines[0].contains(" - %") && lines[0].contains("0 calls"),
        "{r}"
    );
    assert!(
        lines[1].contains(" - %"),
        "share of a parent with no time is undefined: {r}"
    );
    let x = t.time("step/c", || 2 + 2);
    assert_eq!((x, t.calls("step/c")), (4, 1));
}

#[test]
fn plot_writes_svg_with_series_names() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("energy.svg");
    let t: Vec<f64> = (0..200).map(|i| i as f64 * 0.01).collect();
    let kinetic: Vec<f64> = t.iter().map(|x| 0.5 * (x * 3.0).cos().powi(2)).collect();
    let potential: Vec<f64> = t.iter().map(|x| 0.5 * (x * 3.0).sin().powi(2)).collect();
    let total: Vec<f64> = kinetic.iter().zip(&potential).map(|(a, b)| a + b).collect();
    plot_series(
        &path,
        "Energy budget",
        "time [s]",
        &t,
        &[
            ("kinetic", &kinetic),
            ("potential", &potential),
            ("total H", &total),
        ],
    )
    .unwrap();
    let svg = std::fs::read_to_string(&path).unwrap();
    assert!(svg.len() > 1000);
    assert!(svg.trim_start().starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    for s in [
        "kinetic",
        "potential",
        "total H",
        "Energy budget",
        "time [s]",
        "<polyline",
    ] {
        assert!(svg.contains(s), "missing {s}");
    }

    let err = plot_series(&path, "t", "x", &[], &[("a", &[])])
        .unwrap_err()
        .to_string();
    assert!(err.contains("no x values"), "{err}");
    let err = plot_series(
        &path,
        "t",
        "x",
        &[0.0, 1.0],
        &[("b", &[f64::NAN, f64::NAN])],
    );
    assert!(err.is_err());
    // A failed plot leaves the earlier file alone.
    assert_eq!(std::fs::read_to_string(&path).unwrap(), svg);
}
