# The C++ example: forecast, one forecast from an hst export --format aoti package.
#   cmake -S examples/cpp -B build/cpp -DCMAKE_PREFIX_PATH="$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build/cpp
cmake_minimum_required(VERSION 3.18)
project(hst_forecast CXX)

find_package(Torch REQUIRED)

add_executable(forecast forecast.cpp)
target_compile_features(forecast PRIVATE cxx_std_20)
target_link_libraries(forecast PRIVATE ${TORCH_LIBRARIES})
# find the torch libraries where they are when the program runs (the Python environment's torch/lib)
set_target_properties(forecast PROPERTIES BUILD_RPATH "${TORCH_INSTALL_PREFIX}/lib" INSTALL_RPATH "${TORCH_INSTALL_PREFIX}/lib")
