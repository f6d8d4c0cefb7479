#[test]
fn read_pyarrow() {
    let spec = seeq::train::dataset::DatasetSpec::new("/tmp/pa_ds").with_camera("base_0_rgb", "observation.images.cam_high");
    let ds = seeq::train::dataset::LeRobotDataset::open(&spec).unwrap();
    let ep = &ds.episodes[1];
    println!("lens {:?}", ds.episodes.iter().map(|e| e.len()).collect::<Vec<_>>());
    println!("sub {:?}", ep.subtask);
    println!("act0 {:?}", &ep.actions[ep.len()-1][..4]);
    for f in [0, 11, 39] {
        let im = ds.frame_images(1, f).unwrap();
        let img = image::load_from_memory(&im[0].1).unwrap().to_rgb8();
        println!("frame {f} {:?} {:?}", img.dimensions(), img.get_pixel(0, 0));
    }
}
