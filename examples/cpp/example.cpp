// ftact::Engine in use: open, plan on a planner thread while the main thread acts, and an error
// reported as an exception.
//
//   g++ -std=c++17 example.cpp $(pkg-config --cflags --libs ftact) -lpthread -o example
//   ./example MODEL_DIR [ACTS=10]
#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <thread>
#include <vector>

#include "ftact.hpp"

#include <string_view>

int main(int argc, char **argv) {
    if (argc < 2) {
        std::fprintf(stderr, "usage: %s MODEL_DIR [ACTS=10]\n", argv[0]);
        return 2;
    }
    int n_acts = argc > 2 ? std::atoi(argv[2]) : 10;
    try {
        ftact_options opt;
        ftact_options_init(&opt);
        opt.plan_threads = 2;
        ftact::Engine engine(argv[1], &opt);
        const ftact_model_info &mi = engine.info();
        std::printf("model %ux%u, %u image(s), action chunk %u x %u\n", mi.image_width, mi.image_height, mi.n_images,
                    mi.horizon, mi.action_dim);
        // text needs the model directory's tokenizer.json; without one, token ids
        try {
            engine.set_instruction(std::string_view("pick up the red block"));
            std::printf("instruction: text\n");
        } catch (const ftact::Error &e) {
            if (e.status() != FTACT_E_UNSUPPORTED) throw;
            engine.set_instruction(std::vector<int64_t>{20, 21, 22});
            std::printf("instruction: ids (no tokenizer.json)\n");
        }

        std::vector<uint8_t> pixels(size_t(mi.image_width) * mi.image_height * 3);
        for (size_t i = 0; i < pixels.size(); i++) pixels[i] = uint8_t(i * 31);
        std::vector<ftact_image> images(mi.n_images,
                                        ftact_image{pixels.data(), mi.image_width, mi.image_height, 0, FTACT_PIXEL_RGB8});
        std::vector<float> state(mi.action_dim, 0.0f);
        ftact_observation obs = ftact::observation();
        obs.images = images.data();
        obs.n_images = images.size();
        obs.state = state.data();
        obs.n_state = state.size();

        ftact::Outputs out = engine.make_outputs();
        ftact::ActInfo first = engine.step(obs, out);
        std::printf("step: plan %.2f ms, act %.2f ms, plan_seq %llu\n", first.plan_ms, first.act_ms,
                    (unsigned long long)first.plan_seq);

        std::atomic<bool> stop{false};
        std::thread planner([&] {
            while (!stop.load()) engine.plan(obs);  // plan and act may overlap (DESIGN section 4)
        });
        uint64_t last = 0;
        for (int i = 0; i < n_acts; i++) {
            obs.seed = uint64_t(i);
            ftact::ActInfo a = engine.act(obs, out);
            if (a.plan_seq < last) throw std::runtime_error("plan_seq went back");
            last = a.plan_seq;
            std::printf("act %d: %.2f ms on plan_seq %llu, actions[0] = %.4f\n", i, a.act_ms,
                        (unsigned long long)a.plan_seq, out.actions.empty() ? 0.0 : out.actions[0]);
        }
        stop = true;
        planner.join();

        // misuse is an exception with the status and the message
        ftact_observation bad = obs;
        bad.n_state = state.size() + 1;
        try {
            engine.act(bad, out);
            std::printf("error: a wrong n_state was accepted\n");
            return 1;
        } catch (const ftact::Error &e) {
            std::printf("caught ftact::Error status %d: %s\n", e.status(), e.what());
            if (e.status() != FTACT_E_INVALID_ARGUMENT) return 1;
        }
        try {
            ftact::Engine missing("/nonexistent/ftact-model");
            return 1;
        } catch (const ftact::Error &e) {
            std::printf("caught ftact::Error status %d: %s\n", e.status(), e.what());
            if (e.status() != FTACT_E_IO) return 1;
        }
    } catch (const ftact::Error &e) {
        std::fprintf(stderr, "ftact error %d: %s\n", e.status(), e.what());
        return 1;
    }
    std::printf("example: ok\n");
    return 0;
}
