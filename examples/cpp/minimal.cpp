// A C++ client of include/codemapping.h, as a SLAM system written in C++ (ORB-SLAM3) would use it:
// an RAII handle, std::vector buffers, the two-call size protocol. Three keyframes of a camera
// sliding in front of a textured wall at z = 2 m; prints "ok" and exits 0.
// Build: c++ -std=c++17 -I include examples/cpp/minimal.cpp -L target/release -lcodemapping -o minimal_cpp
// Run:   LD_LIBRARY_PATH=target/release ./minimal_cpp
#include <cmath>
#include <cstdio>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "codemapping.h"

namespace {

struct MapperDeleter {
    void operator()(cm_mapper* m) const { cm_mapper_destroy(m); }
};
using Mapper = std::unique_ptr<cm_mapper, MapperDeleter>;

void check(cm_status s, const char* what) {
    if (s != CM_OK) throw std::runtime_error(std::string(what) + ": " + cm_last_error());
}

struct Frame {
    std::vector<float> gray;
    std::vector<cm_observation> obs;
    cm_keyframe kf{};
};

Frame make_frame(uint64_t i) {
    const uint32_t w = 160, h = 120;
    const double fx = 140.0, cx = 79.5, cy = 59.5, tx = 0.03 * double(i);
    Frame f;
    f.gray.resize(w * h);
    for (uint32_t y = 0; y < h; ++y)
        for (uint32_t x = 0; x < w; ++x)
            f.gray[y * w + x] = 0.5f + 0.4f * float(std::sin(((x - cx) * 2.0 / fx + tx) * 20.0));
    for (uint64_t l = 0; l < 200; ++l) {
        const double wx = -1.0 + 0.02 * double(l % 100), wy = -0.6 + 0.6 * double(l / 100), wz = 2.0;
        const double u = fx * (wx - tx) / wz + cx, v = fx * wy / wz + cy;
        if (u < 0 || v < 0 || u > w - 1 || v > h - 1) continue;
        f.obs.push_back(cm_observation{float(u), float(v), float(wz), 0.5f, l});
    }
    f.kf.id = i;
    f.kf.timestamp = 0.1 * double(i);
    f.kf.fx = fx; f.kf.fy = fx; f.kf.cx = cx; f.kf.cy = cy;
    f.kf.width = w; f.kf.height = h;
    const double t[16] = {1, 0, 0, tx, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    for (int k = 0; k < 16; ++k) f.kf.t_wc[k] = t[k];
    f.kf.gray = f.gray.data();
    f.kf.gray_len = f.gray.size();
    f.kf.observations = f.obs.data();
    f.kf.num_observations = f.obs.size();
    return f;
}

}  // namespace

int main() {
    try {
        cm_options opt{};
        opt.voxel_size = 0.04f;
        opt.truncation_voxels = 4.0f;
        opt.max_blocks = 4096;  // voxel blocks on demand
        opt.refinement = 1;     // always: auto (0) skips it for the embedded weights (no per-pixel code basis)
        cm_mapper* raw = nullptr;
        check(cm_mapper_create(nullptr, &opt, &raw), "cm_mapper_create");
        Mapper mapper(raw);

        std::vector<Frame> frames;
        for (uint64_t i = 0; i < 3; ++i) frames.push_back(make_frame(i));
        for (uint64_t i = 0; i < 3; ++i) {
            std::vector<uint64_t> window;
            for (uint64_t j = 0; j <= i; ++j) window.push_back(j);
            frames[i].kf.gray = frames[i].gray.data();  // the vector moved: refresh the pointers
            frames[i].kf.observations = frames[i].obs.data();
            check(cm_submit_window(mapper.get(), &frames[i].kf, 1, window.data(), window.size(), nullptr), "cm_submit_window");
        }
        check(cm_flush(mapper.get()), "cm_flush");

        uint32_t w = 0, h = 0, rev = 0;
        float probe = 0;
        if (cm_get_depth(mapper.get(), 2, &probe, nullptr, 1, &w, &h, &rev) != CM_ERR_BUFFER_TOO_SMALL) throw std::runtime_error("size query");
        std::vector<float> depth(size_t(w) * h), sigma(size_t(w) * h);
        check(cm_get_depth(mapper.get(), 2, depth.data(), sigma.data(), depth.size(), &w, &h, &rev), "cm_get_depth");
        size_t valid = 0;
        for (float d : depth) valid += d > 0;
        if (valid < depth.size() / 2 || rev < 1) throw std::runtime_error("keyframe 2: too little depth or not refined");

        size_t nv = 0, nt = 0;
        cm_status s = cm_extract_mesh(mapper.get(), nullptr, nullptr, 0, nullptr, 0, &nv, &nt);
        if (s != CM_ERR_BUFFER_TOO_SMALL && !(s == CM_OK && nv == 0)) check(s, "cm_extract_mesh sizes");
        std::vector<float> pos(3 * nv), nrm(3 * nv);
        std::vector<uint32_t> tri(3 * nt);
        check(cm_extract_mesh(mapper.get(), pos.data(), nrm.data(), nv, tri.data(), nt, &nv, &nt), "cm_extract_mesh");
        for (uint32_t i : tri)
            if (i >= nv) throw std::runtime_error("triangle index out of range");

        Frame bad = make_frame(3);
        bad.obs[0].depth_z = NAN;
        bad.kf.observations = bad.obs.data();
        const uint64_t window[2] = {2, 3};
        if (cm_submit_window(mapper.get(), &bad.kf, 1, window, 2, nullptr) != CM_ERR_INVALID ||
            std::string(cm_last_error()).find("keyframe 3") == std::string::npos)
            throw std::runtime_error("a NaN depth was not rejected by name");

        std::printf("ok: %ux%u depth, %zu valid pixels, revision %u; mesh %zu vertices, %zu triangles\n", w, h, valid, rev, nv, nt);
        return 0;
    } catch (const std::exception& e) {
        std::fprintf(stderr, "%s\n", e.what());
        return 1;
    }
}
